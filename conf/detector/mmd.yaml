# Gaussian-kernel MMD anomaly test (Eqn. 1) on standardized features.
_target_: toil.detectors.GaussianMMD
name: mmd
bandwidth: auto      # auto (validation rollouts) | median (the paper-style heuristic) | a number
candidates: null     # tried by `auto`; null: the domain's bandwidth_candidates if it has them, else [0.05, 0.1, 0.2, 0.4, median]
# Variants of the selection rule (docs/architecture.md "Selection variants"). null: the domain's
# own choice (`selection_defaults()`: the hand has one, docs/manip.md), else the paper's
# (condition_weight 1, the rest false). condition_weight: the condition's standardized columns
# (dynamics parameter / observation) are multiplied by this (a bandwidth h / w for that group).
# sticky: keep the current controller while it covers, and when none covers. progress: a kept
# controller's knot advances along its plan (no nearest-knot look-up). knot_query: a learned
# feed-forward is queried at its knot's feature row, so it advances with the knot.
condition_weight: null
sticky: null
progress: null
knot_query: null
fallback: null       # least_score (the paper) | nearest_knot: used when no controller covers
identify: null       # none (the rule above at every step) | plan: commit to the first pick's plan, then use its member whose parameters best explain the observed transitions | library: the same, moving to another plan when its controllers explain them better (toil/selection.py)
