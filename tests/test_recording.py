"""log=rerun recordings and scripts/plot.py, on tiny real runs (no mocks)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import run_script

ROOT = Path(__file__).resolve().parent.parent
TINY = ["n_train=4", "n_test=4", "n_val=4"]

pytest.importorskip("rerun", reason="rerun-sdk is part of the test extra")


def run(script, *args):
    return run_script(script, *args, timeout=600)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("recorded_run")
    res = run("train.py", f"hydra.run.dir={out}", *TINY, "log=rerun")
    assert res.returncode == 0, res.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def reloaded(recorded_run):
    """The run's domain, generator, test tasks and saved rollouts, rebuilt from its directory."""
    from omegaconf import OmegaConf

    from toil.cli import build_domain, make_tasks
    from toil.generator import TrajectoryGenerator

    cfg = OmegaConf.load(recorded_run / ".hydra" / "config.yaml")
    domain = build_domain(cfg)
    generator = TrajectoryGenerator.load(recorded_run / "generator.npz", domain)
    _, _, test_tasks = make_tasks(domain, cfg)
    saved = dict(np.load(recorded_run / "rollouts.npz", allow_pickle=False))
    return cfg, domain, generator, test_tasks, saved


def entity_chunks(path, entity):
    from rerun.chunk import RrdReader

    return [c.to_record_batch() for c in RrdReader(str(path)).stream().to_chunks()
            if str(c.entity_path) == "/" + entity]


@pytest.mark.slow
def test_recording_has_selected_controller_and_mmd_as_the_rollout_recorded_them(recorded_run, reloaded):
    from toil.recording import read_scalars, rollout_entity
    from toil.rollout import generator_policy, rollout

    cfg, domain, generator, test_tasks, saved = reloaded
    rrd = recorded_run / "rollouts.rrd"
    for i, task in enumerate(test_tasks):
        n = int(saved["n_steps"][i])
        # the same test task, rolled out again with the MMD scores recorded on the hot path
        again = rollout(domain, generator_policy(generator, record_scores=True), task, cfg.max_steps,
                        record_scores=True)
        np.testing.assert_allclose(again.states, saved["states"][i], rtol=0, atol=1e-9)  # another process
        steps, selected = read_scalars(rrd, f"{rollout_entity(i)}/selected")
        np.testing.assert_array_equal(steps, np.arange(n))
        np.testing.assert_array_equal(selected[:, 0], saved["selected"][i, :n])
        _, covered = read_scalars(rrd, f"{rollout_entity(i)}/covered")
        np.testing.assert_array_equal(covered[:, 0].astype(bool), saved["covered"][i, :n])
        steps, mmd = read_scalars(rrd, f"{rollout_entity(i)}/mmd")
        assert mmd.shape == (n, len(generator))
        np.testing.assert_allclose(mmd, again.mmd[:n], rtol=0, atol=1e-9)
        _, thresholds = read_scalars(rrd, f"{rollout_entity(i)}/threshold")
        np.testing.assert_allclose(thresholds, np.broadcast_to(generator.selector.thresholds, (n, len(generator))))
        _, state = read_scalars(rrd, f"{rollout_entity(i)}/state")
        np.testing.assert_allclose(state, saved["states"][i, :n + 1])
        sim_time, duration = read_scalars(rrd, f"{rollout_entity(i)}/duration", timeline="sim_time")
        np.testing.assert_allclose(duration[:, 0], saved["durations"][i, :n])
        np.testing.assert_allclose(sim_time, np.concatenate([[0], np.cumsum(saved["durations"][i, :n - 1])]),
                                   atol=1e-9)


def test_recording_draws_each_path_segment_and_marks_anomalies(recorded_run, reloaded):
    from toil.recording import rollout_entity

    *_, saved = reloaded
    rrd = recorded_run / "rollouts.rrd"
    assert entity_chunks(rrd, "world/obstacles") and entity_chunks(rrd, "world/goal")
    for i in range(len(saved["n_steps"])):
        n = int(saved["n_steps"][i])
        (path,) = entity_chunks(rrd, f"world/{rollout_entity(i)}/path")
        strips = path.column("LineStrips2D:strips").to_pylist()[0]
        assert len(strips) == n  # one segment per step, each in its controller's colour
        assert len(path.column("LineStrips2D:colors").to_pylist()[0]) == n
        anomalies = entity_chunks(rrd, f"world/{rollout_entity(i)}/anomalies")
        n_uncovered = int(np.sum(~saved["covered"][i, :n]))
        if n_uncovered:
            assert len(anomalies[0].column("Points2D:positions").to_pylist()[0]) == n_uncovered
        else:
            assert not anomalies
        assert entity_chunks(rrd, f"world/{rollout_entity(i)}/oracle")


def test_recording_has_one_event_per_oracle_call(recorded_run):
    from toil.recording import read_scalars

    m = json.loads((recorded_run / "metrics.json").read_text())
    rrd = recorded_run / "rollouts.rrd"
    texts = [t for b in entity_chunks(rrd, "training/oracle") for t in b.column("TextLog:text").to_pylist()]
    assert len(texts) == m["oracle_calls"] and all(t[0].startswith("oracle call") for t in texts)
    assert all("initial" in t[0] for t in texts[:4])
    calls, ok_so_far = read_scalars(rrd, "training/oracle_trajectories", timeline="oracle_call")
    np.testing.assert_array_equal(calls, np.arange(m["oracle_calls"]))
    assert ok_so_far[-1, 0] == m["oracle_calls"] - m["oracle_failures"]


def test_replay_refuses_a_rollout_it_cannot_reproduce(reloaded):
    from toil.recording import replay_decisions

    *_, generator, _, saved = reloaded
    r = _saved_rollout(saved, 0)
    assert replay_decisions(generator, r).scores.shape == (r.n_steps, len(generator))
    other = (r.selected[0] + 1) % len(generator)
    tampered = _saved_rollout(saved, 0, selected=np.concatenate([[other], r.selected[1:]]))
    with pytest.raises(RuntimeError, match="differs from the rollout at step 0"):
        replay_decisions(generator, tampered)


def _saved_rollout(saved, i, **changes):
    from toil.types import Rollout

    fields = dict(states=saved["states"][i], controls=saved["controls"][i], durations=saved["durations"][i],
                  selected=saved["selected"][i], covered=saved["covered"][i], success=bool(saved["success"][i]),
                  outcome=str(saved["outcome"][i]), n_steps=int(saved["n_steps"][i]),
                  control_time_s=float(saved["control_time_s"][i]), params=saved["params"][i],
                  condition=saved["condition"][i])
    return Rollout(**{**fields, **changes})


@pytest.mark.slow
def test_logging_off_writes_no_recording_and_never_imports_rerun(tmp_path):
    code = (
        "import sys; from pathlib import Path\n"
        "from hydra import compose, initialize_config_dir\n"
        "from toil.cli import CONF_DIR, train_main\n"
        "with initialize_config_dir(config_dir=str(CONF_DIR), version_base='1.3'):\n"
        f"    cfg = compose('config', overrides={TINY + ['log=none']!r})\n"
        f"train_main(cfg, Path({str(tmp_path)!r}))\n"
        "print('RERUN_IMPORTED' if 'rerun' in sys.modules or 'toil.recording' in sys.modules else 'CLEAN')\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1] == "CLEAN"
    assert (tmp_path / "metrics.json").is_file() and not (tmp_path / "rollouts.rrd").exists()


@pytest.mark.slow
def test_plot_writes_figure1_and_mmd_pngs(recorded_run):
    import matplotlib.image

    res = run("plot.py", str(recorded_run))
    assert res.returncode == 0, res.stderr[-3000:]
    for name in ("figure1.png", "mmd.png"):
        image = matplotlib.image.imread(recorded_run / name)
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 300, name
        assert image[..., :3].std() > 0.05, name  # not a blank canvas


def test_plot_writes_a_benchmark_chart_from_benchmark_json(tmp_path):
    import matplotlib.image

    rows = [{"algo": "toil", "success_rate": 1.0, "generation_time_s": 0.0011, "training_time_s": 4.0,
             "oracle_calls": 30},
            {"algo": "trajopt", "success_rate": 1.0, "generation_time_s": 0.033, "training_time_s": 0.0,
             "oracle_calls": 0},
            {"algo": "supervised", "success_rate": 0.4, "generation_time_s": 0.0009, "training_time_s": 3.0,
             "oracle_calls": 30}]
    (tmp_path / "benchmark.json").write_text(json.dumps(rows))
    res = run("plot.py", str(tmp_path))
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines() == [str(tmp_path / "benchmark.png")]
    assert matplotlib.image.imread(tmp_path / "benchmark.png").shape[1] > 300


def test_plot_rejects_a_directory_with_nothing_to_plot(tmp_path):
    res = run("plot.py", str(tmp_path))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "no benchmark.json" in res.stderr and "Traceback" not in res.stderr
