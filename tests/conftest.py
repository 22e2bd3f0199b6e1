import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DEFAULT_OBSTACLES = [[1.5, 20.0, 4.0], [-4.0, 42.0, 4.0], [3.5, 62.0, 4.0], [-2.0, 82.0, 3.0]]

# Plain helpers shared by test files (`from conftest import ...`): marks and subprocess launchers
# cannot be fixtures.
HAS_HAND = all(importlib.util.find_spec(m) is not None for m in ("mujoco", "cma"))
needs_hand = pytest.mark.skipif(not HAS_HAND, reason="the hand needs the manip extra (mujoco, cma)")

def replaying_generator(domain, trajectories, rule, bandwidth=0.5, **generator_keys):
    """A generator of plain replaying controllers (no regressor, no feedback) over `trajectories`,
    with `rule`; `generator_keys` (recovery plans, a start rating) go to TrajectoryGenerator."""
    from toil.controllers import ControllerSpec
    from toil.generator import FeatureScaler, TrajectoryGenerator, build_local_controller

    spec = ControllerSpec("plain", None, False)
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajectories]))
    gen = TrajectoryGenerator(domain, scaler, bandwidth, spec, (), rule=rule, **generator_keys)
    for t in trajectories:
        gen.add(build_local_controller(domain, t, scaler, spec, ()))
    return gen


CHECKER = ROOT / "scripts" / "check_rollouts.py"
# runs the checker in a Python whose import system refuses the project's packages
NO_PROJECT = """
import runpy, sys
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('toil', 'domains'):
            raise ImportError('the outside checker imported ' + name)
sys.meta_path.insert(0, Refuse())
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name='__main__')
"""


def run_script(script: str, *args, timeout: float = 900, cwd=ROOT) -> subprocess.CompletedProcess:
    """scripts/<script> with args in a subprocess (its stdout, stderr and exit code)."""
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def one_error_line(out: subprocess.CompletedProcess) -> str:
    """The one stderr line of a run refused for bad input (exit 2); fails on anything else."""
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2 and len(lines) == 1, (out.returncode, out.stderr[-3000:])
    return lines[0]


def load_script(script: str):
    """scripts/<script> imported as a module (its `__main__` block not run), for its functions."""
    spec = importlib.util.spec_from_file_location(f"{Path(script).stem}_under_test", ROOT / "scripts" / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def check(run_dir) -> subprocess.CompletedProcess:
    """scripts/check_rollouts.py on run_dir, unable to import toil or domains."""
    return subprocess.run([sys.executable, "-c", NO_PROJECT, str(CHECKER), str(run_dir)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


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
