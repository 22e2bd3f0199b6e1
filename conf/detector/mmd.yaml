# Gaussian-kernel MMD anomaly test (Eqn. 1) on standardized features.
_target_: toil.detectors.GaussianMMD
name: mmd
bandwidth: auto      # auto (validation rollouts) | median (the paper-style heuristic) | a number
candidates: [0.05, 0.1, 0.2, 0.4, median]   # tried by `auto`
