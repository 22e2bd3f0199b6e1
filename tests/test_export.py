"""Export for deployment (toil/export.py, scripts/export.py): the ONNX graph gives what
`TrajectoryGenerator.act` gives on the states test rollouts visit (at most 1e-5), loads in a
fresh onnxruntime process that imports nothing of the project, and what it cannot represent
is refused with the reason."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from omegaconf import OmegaConf  # noqa: E402

from conftest import run_script  # noqa: E402
from toil.detectors import EnsembleDisagreement, KNNDistance  # noqa: E402
from toil.evaluation import evaluate_generator, save_rollouts  # noqa: E402
from toil.export import (ExportError, build_model, export_onnx, onnx_session, parity, rollout_episodes,  # noqa: E402
                         rollout_queries)
from toil.generator import (ControllerSpec, FeatureScaler, SelectionRule, TrajectoryGenerator,  # noqa: E402
                            build_local_controller)
from toil.learners.forest import RandomForest  # noqa: E402
from toil.learners.mlp import MLPEnsemble  # noqa: E402

TOLERANCE = 1e-5
SPECS = {"tvlqr": ControllerSpec("tvlqr", None, True),
         "tvlqr_no_feedback": ControllerSpec("tvlqr", None, False),
         "mlp": ControllerSpec("mlp", MLPEnsemble(3, hidden=8, depth=2, max_iter=60), True),
         "mlp_sobolev": ControllerSpec("mlp", MLPEnsemble(2, hidden=8, depth=1, max_iter=60, activation="relu"), True,
                                       fit_on="sobolev")}
DETECTORS = {"mmd": None, "knn": KNNDistance(1), "knn3": KNNDistance(3),
             "ensemble": EnsembleDisagreement(n_members=4, n_features=32, bandwidth=1.0)}
SPECS["rf"] = ControllerSpec("rf", RandomForest(3, bootstrap=False), True)
# the hand's rule (sticky, progress, knot_query, nearest-knot fallback) and its parts
RULES = {"hand": SelectionRule(sticky=True, progress=True, knot_query=True, fallback="nearest_knot"),
         "sticky": SelectionRule(sticky=True), "progress": SelectionRule(progress=True),
         "nearest_fallback": SelectionRule(fallback="nearest_knot")}


def make_generator(domain, trajectories, spec, detector=None, bandwidth=0.1, feedback=(0,)):
    trajs = [t for t in trajectories if t]
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    fb = feedback if spec.feedback else ()
    gen = TrajectoryGenerator(domain, scaler, None if detector is not None else bandwidth, spec, fb,
                              detector=detector)
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, fb))
    return gen


def rollout_states(gen, tmp_path, n_tasks=6):
    """The states the generator's own test rollouts act on (through rollouts.npz), and far ones."""
    tasks = gen.domain.sample_tasks(n_tasks, np.random.default_rng([1, 2]))
    save_rollouts(tmp_path / "rollouts.npz", gen.domain, evaluate_generator(gen, tasks, 30))
    X, C = rollout_queries(tmp_path / "rollouts.npz")
    rng = np.random.default_rng(0)
    far = X[:40] + rng.normal(0.0, [5.0, 5.0, 2.0, 1.0], (min(40, len(X)), 4))  # uncovered: the fallback
    far[:, 2] += rng.choice([0.0, 7.0, -7.0], len(far))  # headings beyond one turn
    plans = [c.trajectory for c in gen.controllers]  # on the plans: covered
    knots = np.vstack([t.states[:-1] for t in plans])
    knot_c = np.vstack([np.repeat(t.condition[None], t.horizon, axis=0) for t in plans])
    return (np.vstack([X, far, knots]),
            np.vstack([C, C[:40] + rng.normal(0.0, 3.0, (len(far), 1)), knot_c]))


@pytest.mark.parametrize("detector", sorted(DETECTORS))
@pytest.mark.parametrize("learner", sorted(SPECS))
@pytest.mark.slow
def test_onnx_equals_act_on_the_test_rollouts_states(airplane, small_trajectories, tmp_path, learner, detector):
    gen = make_generator(airplane, small_trajectories, SPECS[learner], DETECTORS[detector])
    X, C = rollout_states(gen, tmp_path)
    path = export_onnx(gen, tmp_path / "generator.onnx")
    result = parity(gen, onnx_session(path), X, C)
    assert result["controller_mismatches"] == 0, result
    assert result["max_abs_control"] <= TOLERANCE and result["max_abs_duration"] <= TOLERANCE, result
    covered = [gen.act(x, c)[2].covered for x, c in zip(X, C)]
    assert any(covered) and not all(covered)  # both branches of Algorithm 2 were exercised


def test_partial_setting_exports_with_the_observation_as_condition(airplane, small_trajectories, tmp_path):
    gen = make_generator(airplane, small_trajectories, SPECS["tvlqr"], feedback=())  # no feedback on o
    X, C = rollout_states(gen, tmp_path)
    result = parity(gen, onnx_session(build_model(gen)), X, C)
    assert result["controller_mismatches"] == 0 and result["max_abs_control"] <= TOLERANCE


def episodes_of(gen, tmp_path, n_tasks=6):
    """The generator's own test rollouts as episodes, and disturbed copies of them (states off
    the plans, where the stateful rule keeps, falls back and advances)."""
    tasks = gen.domain.sample_tasks(n_tasks, np.random.default_rng([1, 2]))
    save_rollouts(tmp_path / "rollouts.npz", gen.domain, evaluate_generator(gen, tasks, 30))
    episodes = rollout_episodes(tmp_path / "rollouts.npz")
    rng = np.random.default_rng(0)
    shaken = [(s + rng.normal(0.0, [3.0, 3.0, 0.5, 0.2], s.shape) * (rng.random((len(s), 1)) < 0.3), c)
              for s, c in episodes]
    return episodes + shaken


@pytest.mark.parametrize("rule", sorted(RULES))
@pytest.mark.parametrize("learner", ["tvlqr", "rf", "mlp"])
@pytest.mark.slow
def test_a_stateful_rule_exports_with_its_per_episode_state_as_input_and_output(airplane, small_trajectories,
                                                                                 tmp_path, learner, rule):
    gen = make_generator(airplane, small_trajectories, SPECS[learner], None).with_rule(RULES[rule])
    model = build_model(gen)
    assert [i.name for i in model.graph.input] == ["state", "condition", "memory_index", "memory_knot"]
    result = parity(gen, onnx_session(model), episodes_of(gen, tmp_path))
    assert result["controller_mismatches"] == 0, result
    assert result["max_abs_control"] <= 1e-9 and result["max_abs_duration"] <= 1e-9, result


def test_a_forest_exports_exactly(airplane, small_trajectories, tmp_path):
    gen = make_generator(airplane, small_trajectories, SPECS["rf"], None)
    X, C = rollout_states(gen, tmp_path)
    result = parity(gen, onnx_session(build_model(gen)), X, C)
    assert result["controller_mismatches"] == 0 and result["max_abs_control"] <= 1e-12, result


# a Python whose import system refuses the project's packages: the file must run without them
STANDALONE = """
import sys
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('toil', 'domains', 'torch'):
            raise ImportError('the standalone runner imported ' + name)
sys.meta_path.insert(0, Refuse())
import numpy as np, onnxruntime as ort
session = ort.InferenceSession(sys.argv[1], providers=['CPUExecutionProvider'])
z = np.load(sys.argv[2])
control, duration, controller = session.run(['control', 'duration', 'controller'],
                                            {'state': z['state'], 'condition': z['condition']})
assert [i.name for i in session.get_inputs()] == ['state', 'condition']
assert control.shape == z['control'].shape and duration.shape == (len(z['state']),)
assert controller.dtype == np.int64 and controller.shape == (len(z['state']),)
assert np.abs(control - z['control']).max() <= 1e-5 and np.abs(duration - z['duration']).max() <= 1e-5
assert (controller == z['controller']).all()
print('standalone ok', len(z['state']))
"""


@pytest.mark.slow


def test_exported_file_runs_in_a_fresh_onnxruntime_process_without_toil(airplane, small_trajectories, tmp_path):
    gen = make_generator(airplane, small_trajectories, SPECS["mlp"])
    X, C = rollout_states(gen, tmp_path)
    steps = [gen.act(x, c) for x, c in zip(X, C)]
    np.savez(tmp_path / "expected.npz", state=X, condition=C,
             control=np.array([np.asarray(s[0], float).reshape(-1) for s in steps]),
             duration=np.array([s[1] for s in steps]), controller=np.array([s[2].index for s in steps]))
    path = export_onnx(gen, tmp_path / "generator.onnx")
    out = subprocess.run([sys.executable, "-c", STANDALONE, str(path), str(tmp_path / "expected.npz")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "standalone ok" in out.stdout, out.stderr[-2000:]


class NoSpecAirplane:
    """The airplane's methods, but a domain that describes no hot path (as the hand does not)."""

    def __init__(self, domain):
        self._domain = domain

    def __getattr__(self, name):
        if name in ("hot_path_spec",):
            raise AttributeError(name)
        return getattr(self._domain, name)


@pytest.mark.parametrize("case, reason", [("no_spec", "HotPathSpec.*OnnxFeatures"), ("identify", "identify=plan")])
def test_what_the_graph_cannot_represent_is_refused_with_the_reason(airplane, small_trajectories, case, reason):
    domain = NoSpecAirplane(airplane) if case == "no_spec" else airplane
    gen = make_generator(domain, small_trajectories, SPECS["tvlqr"], None)
    if case == "identify":  # it simulates every member's dynamics: no graph for that
        gen = gen.with_rule(SelectionRule(identify="plan"))
    with pytest.raises(ExportError, match=reason):
        build_model(gen)


def compose(overrides=()):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from toil.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose("config", overrides=list(overrides))


def run_dir_with(gen, tmp_path, overrides=()) -> Path:
    run_dir = tmp_path / "run"
    (run_dir / ".hydra").mkdir(parents=True)
    OmegaConf.save(compose(overrides), run_dir / ".hydra" / "config.yaml")
    gen.save(run_dir / "generator.npz")
    return run_dir


def export_cli(*args):
    return run_script("export.py", *args, timeout=300)


@pytest.mark.slow
def test_export_script_writes_the_file_and_checks_parity_on_the_run_rollouts(airplane, small_trajectories,
                                                                             tmp_path):
    gen = make_generator(airplane, small_trajectories, SPECS["tvlqr"])
    run_dir = run_dir_with(gen, tmp_path)
    tasks = airplane.sample_tasks(4, np.random.default_rng([1, 2]))
    save_rollouts(run_dir / "rollouts.npz", airplane, evaluate_generator(gen, tasks, 30))
    out = export_cli(f"run_dir={run_dir}")
    assert out.returncode == 0, out.stderr[-2000:]
    assert (run_dir / "generator.onnx").is_file() and "-> ok" in out.stdout
    import onnx

    model = onnx.load(run_dir / "generator.onnx")
    assert [i.name for i in model.graph.input] == ["state", "condition"]
    assert [o.name for o in model.graph.output] == ["control", "duration", "controller", "knot", "covered"]
    assert (run_dir / "generator_usage.py").is_file()


@pytest.mark.slow
def test_export_script_refuses_identify_with_exit_2(airplane, small_trajectories, tmp_path):
    gen = make_generator(airplane, small_trajectories, SPECS["tvlqr"]).with_rule(SelectionRule(identify="plan"))
    run_dir = run_dir_with(gen, tmp_path)
    out = export_cli(f"run_dir={run_dir}")
    assert out.returncode == 2 and "identify" in out.stderr and "Traceback" not in out.stderr
    assert not (run_dir / "generator.onnx").exists()
    assert export_cli(f"run_dir={tmp_path / 'nowhere'}").returncode == 2


def test_a_norm_bounded_control_exports_with_its_ball(airplane, small_trajectories, tmp_path):
    from test_compiled import _ball_airplane  # the tests folder is on sys.path (pytest prepend mode)

    domain = _ball_airplane(0.5, 0.5)(obstacles=[list(o) for o in airplane.obstacles])
    gen = make_generator(domain, small_trajectories, SPECS["tvlqr"])
    assert gen.policy_path == "compiled"
    X, C = rollout_states(gen, tmp_path)
    check = parity(gen, onnx_session(build_model(gen)), X, C)
    assert check["controller_mismatches"] == 0
    assert max(check["max_abs_control"], check["max_abs_duration"]) <= TOLERANCE
