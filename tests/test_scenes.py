"""Recordings and plots draw any domain through its scene capability (`Draws2D` / `Draws3D`),
with no domain named in toil/: every conf/domain/*.yaml that offers one is drawn here, from
rollouts executed with its own simulator (no training: a plan of clipped random controls)."""

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from test_domain_conformance import DOMAIN_NAMES, built, probe_control
from toil.domain import Draws2D, Draws3D
from toil.recording import Scene2D, Scene3D, rollout_segments, scene_for, state_names
from toil.types import Rollout

ROOT = Path(__file__).resolve().parent.parent
DRAWN = [n for n in DOMAIN_NAMES if isinstance(built(n), (Draws2D, Draws3D))]


def executed_rollouts(domain, n=2, steps=3):
    """Short closed-loop executions with the domain's `step`, stored as a run stores them."""
    rng = np.random.default_rng(0)
    out = []
    for task in domain.sample_tasks(n, rng):
        states = [np.asarray(domain.x0, float)]
        controls, durations, outcome = [], [], "timeout"
        for _ in range(steps):
            u, dt = probe_control(domain, rng)
            result = domain.step(states[-1], u, dt, task.params)
            states.append(result.next_state)
            controls.append(u)
            durations.append(dt)
            if result.status is not None:
                outcome = result.status
                break
        k = len(controls)
        pad = steps - k
        out.append(Rollout(states=np.vstack(states + [states[-1]] * pad),
                           controls=np.vstack(controls + [np.zeros(domain.control_dim)] * pad),
                           durations=np.array(durations + [0.0] * pad), selected=np.full(steps, -1),
                           covered=np.zeros(steps, bool), success=outcome == "goal", outcome=outcome,
                           n_steps=k, control_time_s=0.0, params=task.params, condition=task.condition))
    return out


def load_plot():
    spec = importlib.util.spec_from_file_location("toil_plot", ROOT / "scripts" / "plot.py")
    plot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot)
    return plot


def test_a_domain_without_a_scene_gets_none():
    plain = SimpleNamespace(name="plain", state_dim=2)
    assert scene_for(plain) is None and state_names(plain) == ("s0", "s1")


@pytest.mark.parametrize("name", DRAWN)
def test_the_scene_follows_the_capability_and_draws_the_executed_path(name):
    domain = built(name)
    scene = scene_for(domain)
    assert isinstance(scene, Scene3D if isinstance(domain, Draws3D) else Scene2D)
    assert len(scene.state_names) == domain.state_dim
    rollout = executed_rollouts(domain, n=1)[0]
    if isinstance(scene, Scene2D):
        segments = rollout_segments(scene, rollout)
        assert len(segments) == rollout.n_steps
        ends = scene.points(rollout.states[1:rollout.n_steps + 1])
        np.testing.assert_allclose([s[-1] for s in segments], ends, atol=1e-6)  # each segment ends at its knot
    else:
        replay = scene.replay(rollout)
        assert replay.same, replay.text(rollout.outcome)  # same controls, same verdict


@pytest.mark.parametrize("name", DRAWN)
def test_the_recording_logs_the_world_of_every_drawn_domain(name, tmp_path):
    rr = pytest.importorskip("rerun", reason="rerun-sdk is part of the test extra")
    from rerun.chunk import RrdReader

    domain = built(name)
    scene = scene_for(domain)
    rec = rr.RecordingStream("toil-test")
    path = tmp_path / "world.rrd"
    rec.save(str(path))
    scene.log_world(rec, rr)
    rec.flush()
    rec.disconnect()
    entities = {str(c.entity_path) for c in RrdReader(str(path)).stream().to_chunks()}
    world = domain.world_3d() if isinstance(scene, Scene3D) else domain.world_2d()
    assert {f"/world/{n}" for n in world} <= entities


@pytest.mark.parametrize("name", DRAWN)
def test_the_plot_draws_every_drawn_domain(name, tmp_path):
    import matplotlib.image

    plot = load_plot()
    domain = built(name)
    rollouts = executed_rollouts(domain)
    if isinstance(domain, Draws3D):
        out = plot.paths_plot(tmp_path, domain, rollouts, None)
    else:
        out = plot.figure1(tmp_path, SimpleNamespace(algo=SimpleNamespace(name="trajopt")), domain, rollouts, None)
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 300 and image.shape[1] > 300 and image[..., :3].std() > 0.05
