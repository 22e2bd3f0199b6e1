# Ensemble disagreement (toil.detectors.EnsembleDisagreement, docs/neural.md): each controller gets
# its own small MLP ensemble fit to its knots' progress along the plan (0 at the first knot, 1 at
# the last); a state is covered when the members' standard deviation there is at most `margin` x
# the largest they show at the plan's own segment midpoints. No bandwidth to choose.
_target_: toil.detectors.EnsembleDisagreement
name: ensemble
n_members: 5
hidden: 16
depth: 2
max_iter: 300
learning_rate: 0.01
margin: 1.0
relative: true     # score = disagreement / its largest on the plan itself (false: the raw disagreement)
random_state: 0
# selection variants, as in mmd.yaml (null: the domain's choice, else the paper's)
condition_weight: null
sticky: null
progress: null
knot_query: null
fallback: null       # least_score (the paper) | nearest_knot: used when no controller covers
identify: null       # none (the rule above at every step) | plan: commit to the first pick's plan, then use its member whose parameters best explain the observed transitions | library: the same, moving to another plan when its controllers explain them better (toil/selection.py)
