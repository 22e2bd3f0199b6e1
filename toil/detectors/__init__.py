"""Anomaly detectors that decide whether a local controller covers a state."""

from toil.detectors.mmd import GaussianMMD, StackedMMD, median_heuristic

__all__ = ["GaussianMMD", "StackedMMD", "median_heuristic"]
