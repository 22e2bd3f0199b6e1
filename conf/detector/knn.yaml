# k-nearest-neighbour distance: covered when the k-th nearest knot of a controller is no
# farther than that controller's own widest leave-one-out k-NN gap. No bandwidth to choose.
_target_: toil.detectors.KNNDistance
name: knn
n_neighbors: 1
# selection variants, as in mmd.yaml (null: the domain's choice, else the paper's)
condition_weight: null
sticky: null
progress: null
knot_query: null
fallback: null       # least_score (the paper) | nearest_knot: used when no controller covers
identify: null       # none (the rule above at every step) | plan: commit to the first pick's plan, then use its member whose parameters best explain the observed transitions | library: the same, moving to another plan when its controllers explain them better (toil/selection.py)
