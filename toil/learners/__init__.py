"""Regressors a local controller can use, and the TVLQR feedback it can carry."""

from toil.learners.forest import RandomForest
from toil.learners.tvlqr import tvlqr_gains

__all__ = ["RandomForest", "tvlqr_gains"]
