# Ensemble disagreement (toil.detectors.EnsembleDisagreement, docs/neural.md): each controller gets
# an ensemble of randomized-prior regressors on one random Fourier feature map of the features
# (shared by every plan, length scale `bandwidth`), fit to its knots' progress along the plan; a
# state is covered when the members' standard deviation there is at most `margin` x the largest
# leave-one-out one on the plan's own knots (each knot against members fit to the others).
_target_: toil.detectors.EnsembleDisagreement
name: ensemble
n_members: 16
n_features: 128
bandwidth: auto    # auto (validation rollouts, as the MMD's) | median | a number: the features' length scale
candidates: [0.5*median, median, 2*median]   # tried by `auto` (its own list, not the domain's MMD list: chosen on development instances, docs/neural.md)
noise: 0.001       # the members' observation noise (their prior's variance is 1)
margin: 1.0
relative: true     # score = disagreement / its largest leave-one-out one on the plan itself (false: the raw disagreement)
random_state: 0
# selection variants, as in mmd.yaml (null: the domain's choice, else the paper's)
condition_weight: null
sticky: null
progress: null
knot_query: null
fallback: null       # least_score (the paper) | nearest_knot: used when no controller covers
identify: null       # none (the rule above at every step) | plan: commit to the first pick's plan, then use its member whose parameters best explain the observed transitions | library: the same, moving to another plan when its controllers explain them better (toil/selection.py)
