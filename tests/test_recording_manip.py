"""log=rerun on the hand (domains/manip): the 3D scene from MuJoCo, the replayed animation, the verdict check.

Two short rollouts of the push family's quasi-static plan (one that reaches the goal, one that
tips the cylinder), recorded without a generator, read back from the .rrd."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("cma")
pytest.importorskip("rerun", reason="rerun-sdk is part of the test extra")

from domains.manip import plans  # noqa: E402
from domains.manip.domain import ManipDomain  # noqa: E402
from domains.manip.model import OBJ_POS, OBJ_QUAT  # noqa: E402
from toil.domain import Task  # noqa: E402
from toil.rollout import plan_policy, rollout  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _push_rollout(domain, com, **overrides):
    p = np.array([*com, domain.radius, domain.length])
    scene = domain.scene(p)
    z = plans.initial_guess("push", scene, p[None, :3], domain.hand.table_friction)
    targets, durations = plans.push_plan(domain.x0, scene, {**plans.PUSH.physical(z), **overrides})
    return rollout(domain, plan_policy(targets, durations), Task(params=p, condition=p[:3]), len(durations) + 2)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from dataclasses import replace

    from toil.recording import record_run

    domain = ManipDomain()
    ok = _push_rollout(domain, [0.01, 0.0, 0.08])
    tipped = _push_rollout(domain, [0.01, 0.0, 0.08], height_frac=0.95)
    assert (ok.outcome, tipped.outcome) == ("goal", "tipped")
    wrong = replace(ok, outcome="tipped", success=False)  # a stored verdict the replay cannot give
    run_dir = tmp_path_factory.mktemp("manip_rerun")
    ctx = SimpleNamespace(domain=domain, run_dir=run_dir, ledger=SimpleNamespace(events=[], directory=None))
    path = record_run({"file": "rollouts.rrd", "fps": 25}, ctx, [ok, tipped, wrong], None)
    return domain, [ok, tipped, wrong], path


def _chunks(path, entity):
    from rerun.chunk import RrdReader

    return [c.to_record_batch() for c in RrdReader(str(path)).stream().to_chunks()
            if str(c.entity_path) == "/" + entity]


def _column(path, entity, column, timeline):
    """(stamps, rows) of one component of an entity on one timeline, sorted by time."""
    stamps, rows = [], []
    for b in _chunks(path, entity):
        if timeline in b.schema.names and column in b.schema.names:
            t = b.column(timeline).to_numpy(zero_copy_only=False)
            stamps.extend(t.astype("int64") / 1e9 if t.dtype.kind == "m" else t)
            rows.extend(b.column(column).to_pylist())
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], [rows[j] for j in order]


def _static(path, entity, column):
    (value,) = [b.column(column).to_pylist()[0] for b in _chunks(path, entity)
                if column in b.schema.names and "step" not in b.schema.names and "sim_time" not in b.schema.names]
    return value


def _rotate(q_xyzw, v):
    x, y, z, w = q_xyzw
    u = np.array([x, y, z])
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def test_the_cylinder_is_drawn_where_the_state_has_it(recorded):
    domain, rollouts, path = recorded
    for i, r in enumerate(rollouts[:2]):
        n, base = r.n_steps, f"world/rollouts/{i:03d}"
        radius, length = _static(path, f"{base}/cylinder", "Cylinders3D:radii"), \
            _static(path, f"{base}/cylinder", "Cylinders3D:lengths")
        np.testing.assert_allclose([radius[0], length[0]], r.params[3:], rtol=1e-6)
        steps, centers = _column(path, f"{base}/cylinder", "Cylinders3D:centers", "step")
        _, quats = _column(path, f"{base}/cylinder", "Cylinders3D:quaternions", "step")
        np.testing.assert_array_equal(steps, np.arange(n + 1))
        np.testing.assert_allclose(centers[0][0], r.states[0, OBJ_POS] + [0, 0, r.params[4] / 2], atol=1e-6)
        half_axis = np.array([0, 0, r.params[4] / 2])
        for k in range(n + 1):  # the base centre (the state's position) is half a length down the axis
            base_centre = np.asarray(centers[k][0]) - _rotate(np.asarray(quats[k][0]), half_axis)
            np.testing.assert_allclose(base_centre, r.states[k, OBJ_POS], atol=1e-5)
            w, x, y, z = r.states[k, OBJ_QUAT] / np.linalg.norm(r.states[k, OBJ_QUAT])
            assert abs(np.dot(quats[k][0], [x, y, z, w])) == pytest.approx(1.0, abs=1e-5)


def test_fingers_are_the_hands_joint_chains_and_end_at_the_three_tips(recorded):
    domain, rollouts, path = recorded
    base = "world/rollouts/000"
    _, strips = _column(path, f"{base}/fingers", "LineStrips3D:strips", "sim_time")
    _, tips = _column(path, f"{base}/fingertips", "Points3D:positions", "sim_time")
    assert len(strips) == len(tips) > 50
    for frame_strips, frame_tips in zip(strips, tips):
        assert len(frame_strips) == 3 and len(frame_tips) == 3
        chains = np.array(frame_strips)  # (3 fingers, knuckle / middle joint / tip, xyz)
        np.testing.assert_allclose(np.linalg.norm(chains[:, 1] - chains[:, 0], axis=1), domain.hand.prox_len, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(chains[:, 2] - chains[:, 1], axis=1), domain.hand.dist_len, atol=1e-5)
        np.testing.assert_allclose(chains[:, 2], frame_tips, atol=1e-6)
    _, palm = _column(path, f"{base}/palm", "Cylinders3D:centers", "step")
    np.testing.assert_allclose(palm[0][0], rollouts[0].states[0, :3], atol=1e-6)  # palm slides = its position
    assert _chunks(path, "world/table") and _chunks(path, "world/goal/tolerance")
    np.testing.assert_allclose(_static(path, "world/goal", "Points3D:positions")[0][:2], domain.goal, atol=1e-6)


def test_the_replay_is_a_smooth_animation_that_ends_in_the_last_knot(recorded):
    _, rollouts, path = recorded
    for i, r in enumerate(rollouts[:2]):
        n = r.n_steps
        times, centers = _column(path, f"world/rollouts/{i:03d}/cylinder", "Cylinders3D:centers", "sim_time")
        gaps = np.diff(times)
        np.testing.assert_allclose(gaps[:-1], 0.04, atol=2e-3)  # 25 Hz (every 20th 2 ms step)
        assert 0 < gaps[-1] <= 0.04 + 2e-3 and times[0] == 0
        assert times[-1] == pytest.approx(np.sum(r.durations[:n]), abs=1e-6)  # knot ends on sim_time
        _, knots = _column(path, f"world/rollouts/{i:03d}/cylinder", "Cylinders3D:centers", "step")
        np.testing.assert_allclose(centers[-1][0], knots[-1][0], atol=1e-6)  # the replay ends where the rollout did
    (segments,) = [b.column("LineStrips3D:strips").to_pylist()[0] for b in _chunks(path, "world/rollouts/000/path")]
    assert len(segments) == rollouts[0].n_steps


def test_a_replayed_verdict_that_differs_from_the_stored_one_is_logged(recorded):
    _, _, path = recorded
    info = [_static(path, f"rollouts/{i:03d}/info", "TextDocument:text")[0] for i in range(3)]
    assert "verdict goal, stored goal: the same" in info[0]
    assert "verdict tipped, stored tipped: the same" in info[1]
    assert not _chunks(path, "rollouts/000/replay") and not _chunks(path, "rollouts/001/replay")
    (warning,) = [t for b in _chunks(path, "rollouts/002/replay") for t in b.column("TextLog:text").to_pylist()]
    assert "verdict goal, stored tipped: DIFFERENT" in warning[0]


def test_recording_module_knows_no_mujoco():
    import toil.recording

    source = open(toil.recording.__file__).read()
    assert "import mujoco" not in source and "from domains" not in source and "import domains" not in source


def test_plot_draws_the_hands_paths(recorded, tmp_path):
    import importlib.util

    import matplotlib.image

    domain, rollouts, _ = recorded
    spec = importlib.util.spec_from_file_location("toil_plot", ROOT / "scripts" / "plot.py")
    plot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot)
    image = matplotlib.image.imread(plot.paths_plot(tmp_path, domain, rollouts[:2], None))
    assert image.shape[0] > 300 and image.shape[1] > 600 and image[..., :3].std() > 0.05
