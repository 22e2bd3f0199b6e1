import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DEFAULT_OBSTACLES = [[1.5, 20.0, 4.0], [-4.0, 42.0, 4.0], [3.5, 62.0, 4.0], [-2.0, 82.0, 3.0]]


@pytest.fixture(scope="session")
def airplane():
    from domains.airplane.domain import AirplaneDomain

    return AirplaneDomain(obstacles=DEFAULT_OBSTACLES)


@pytest.fixture(scope="session")
def oracle(airplane):
    from domains.airplane.oracle import AirplaneOracle

    return AirplaneOracle(airplane)


@pytest.fixture(scope="session")
def small_trajectories(airplane, oracle):
    tasks = airplane.sample_tasks(6, np.random.default_rng(0))
    return [oracle.solve(airplane.x0, t) for t in tasks]
