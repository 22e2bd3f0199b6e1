"""Anomaly detectors that decide whether a local controller covers a state (the `detector=` group).

The contract every detector follows (scikit-learn style, so `clone` works):
  - `__init__` only stores parameters; `fit(D)` returns self and sets `threshold_`;
  - `score(Q)` -> (n,) anomaly scores, `score > threshold_` means "not covered";
  - `stack(datasets)` -> the same test for K data sets at once, with `score(Q)` -> (B, K),
    `thresholds` (K,), `sizes`, `data_np` (K, n_max, d) and `kernel_terms()` for the
    compiled selection kernel (toil/compiled.py), which knows each `kind` by name (a kind it
    does not know, like `ensemble`, runs on the reference path).
"""

from toil.detectors.ensemble import EnsembleDisagreement, StackedEnsemble
from toil.detectors.knn import KNNDistance, StackedKNN
from toil.detectors.mmd import GaussianMMD, StackedMMD, median_heuristic
from toil.errors import ConfigError

# saved generators name their detector by one of these keys; nothing else is ever imported
DETECTORS = {"mmd": GaussianMMD, "knn": KNNDistance, "ensemble": EnsembleDisagreement}

__all__ = ["DETECTORS", "EnsembleDisagreement", "GaussianMMD", "KNNDistance", "StackedEnsemble", "StackedKNN",
           "StackedMMD", "detector_from_config", "median_heuristic"]


def detector_from_config(cfg) -> object:
    """An unfitted detector prototype from a `detector=` config node (`_target_` + parameters).

    Keys that are not the estimator's parameters (`name`, `candidates`) are rules for
    `toil.algorithms.toil.choose_bandwidth`, not for the detector; a bandwidth given as a
    rule ('auto', 'median') is left at its default until that rule has chosen one.
    """
    from hydra.utils import get_class

    target = cfg.get("_target_", "toil.detectors.GaussianMMD")
    try:
        cls = get_class(target)
    except Exception:
        raise ConfigError("detector._target_", target, f"expected one of {sorted(c.__name__ for c in DETECTORS.values())}")
    if cls not in DETECTORS.values():
        raise ConfigError("detector._target_", target, f"expected one of {sorted(c.__name__ for c in DETECTORS.values())}")
    params = {k: cfg[k] for k in cls._get_param_names() if k in cfg}
    if params.get("bandwidth") in ("auto", "median"):
        params.pop("bandwidth")
    detector = cls(**params)
    detector.fit([[0.0], [1.0]])  # parameters are checked here, before any oracle call
    return cls(**params)


def detector_kind(detector) -> str:
    for kind, cls in DETECTORS.items():
        if type(detector) is cls:
            return kind
    raise TypeError(f"cannot save a detector of type {type(detector).__name__}")
