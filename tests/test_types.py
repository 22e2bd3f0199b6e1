import numpy as np
import pytest

from toil.types import OracleFailure, Trajectory


def make(**over):
    kw = dict(states=np.zeros((4, 2)), controls=np.zeros((3, 1)), durations=np.ones(3),
              params=np.ones(2), condition=np.ones(1))
    kw.update(over)
    return Trajectory(**kw)


def test_valid_trajectory_is_frozen_and_read_only():
    t = make()
    assert t.horizon == 3 and t.n_knots == 4
    with pytest.raises(Exception):
        t.states = np.zeros((4, 2))
    with pytest.raises(ValueError):
        t.states[0, 0] = 1.0


@pytest.mark.parametrize("over, match", [
    ({"states": np.zeros((3, 2))}, "len\\(states\\)"),
    ({"durations": np.ones(2)}, "len\\(durations\\)"),
    ({"durations": np.array([1.0, 0.0, 1.0])}, "positive"),
    ({"controls": np.full((3, 1), np.nan)}, "NaN"),
])
def test_invalid_trajectories_are_rejected(over, match):
    with pytest.raises(ValueError, match=match):
        make(**over)


def test_failure_is_falsy():
    assert not OracleFailure("diverged")
