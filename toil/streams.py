"""Every random stream a run draws from, named once.

A run's streams are numpy SeedSequence keys `[seed, stream, *index]` (`Stream`): training
tasks, validation tasks and every later phase each read their own, so adding draws to one
phase never shifts another's (the test instances above all). A few draws are the same in every
run whatever its seed (probe states that verify a fast path, a fixed subsample): those are
`FixedStream`, keyed by their value alone. The members' values are the keys runs have always
used, so results stay reproducible across versions; `tests/test_streams.py` checks that no two
uses share a key and that nothing in toil/ or scripts/ calls `default_rng` around this module.
"""
from __future__ import annotations

from enum import IntEnum, unique

import numpy as np


@unique
class Stream(IntEnum):
    """Streams keyed on a run's seed: `rng(seed, Stream.X, *index)`."""
    TRAIN = 0               # [seed, 0]: the training tasks
    VALIDATION = 1          # [seed, 1]: the validation tasks (bandwidth choice)
    TEST = 2                # [test_seed, 2]: the test instances, the same for every algorithm
    DAGGER_COINS = 3        # [seed, 3, iteration, task]: DAgger's expert-or-learner coin per task
    DAGGER_SUBSET = 4       # [seed, 4, iteration]: DAgger's subset of training tasks per iteration
    EXPLORE = 5             # [seed, 5, pass]: the adaptive loop's fresh exploration tasks
    CERTIFY = 6             # [seed, 6, certificate]: the adaptive loop's certification tasks
    LARGE_LIBRARY = 7       # [seed, 7]: scripts/bench_policy.py's tasks for a large library
    TEST_DISTURBANCE = 8    # [test_seed, 8, instance]: each test instance's run-time disturbance
    TRAIN_DISTURBANCE = 9   # [seed, 9, task]: a training task's (train_disturbance_level > 0)
    VAL_DISTURBANCE = 10    # [seed, 10, task]: a validation task's
    RECOVERY = 11           # [seed, 11, draw, task]: the recovery phase's disturbed training rollouts
    RATING = 12             # [seed, 12]: the start rating phase's fresh tasks
    RATING_DISTURBANCE = 13  # [seed, 13, task]: their run-time disturbances
    ENSEMBLE_FEATURES = 14  # [random_state, 14, d, F, M]: the ensemble detector's random features and priors


@unique
class FixedStream(IntEnum):
    """Streams that are the same in every run: `fixed_rng(FixedStream.X)`."""
    MEDIAN_SUBSAMPLE = 0    # the median heuristic's subsample of a large feature set
    CONFIG_PROBE = 1        # random rows that try a configured estimator before any oracle call
    TUBE = 2                # TVLQR tube perturbations around a plan's knots (fit_on=tube)
    QUALITY_SUBSAMPLE = 3   # scripts/coverage_quality.py's subsample of visited states (its diagnostics)
    ENV_PROBE = 4           # the task a toil.envs environment draws to size its observation
    PROBE_STATES = 12345    # probe states a fast policy path is verified on against the reference
    INDEX_PROBE = 54321     # probe rows an indexed selection is verified on against brute force
    PROBE_ROLLOUTS = 2468   # probe rollouts a compiled stateful rule is verified on against the reference


def rng(seed: int, stream: Stream, *index: int) -> np.random.Generator:
    """The generator of stream `[seed, stream, *index]`."""
    return np.random.default_rng(key(seed, stream, *index))


def key(seed: int, stream: Stream, *index: int) -> list[int]:
    """The SeedSequence key of a seeded stream, as recorded in metrics.json."""
    return [int(seed), int(Stream(stream)), *(int(i) for i in index)]


def fixed_rng(stream: FixedStream) -> np.random.Generator:
    """The generator of a fixed stream (`default_rng(value)`: the same in every run)."""
    return np.random.default_rng(int(FixedStream(stream)))
