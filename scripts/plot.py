#!/usr/bin/env python
"""Static plots of a run directory, written into it as PNG.

    python scripts/plot.py RUN_DIR

- figure1.png (a run of a domain drawn in a plane, `Draws2D`: the airplane, the quadrotor): the
  paper's Figure 1 views. (a) the layout (the domain's `world_2d()`); (b) the test path with the
  most anomalous states, anomalous (no controller covers) in magenta and covered in blue, beside
  the oracle's trajectory; (c) the training trajectories and every test path, each segment
  coloured by the controller that produced it.
- mmd.png (a run with generator.npz): for the test path of (b), the MMD of the selected
  controller against its threshold, and the least MMD over all controllers, per step.
- paths.png (a run of a domain drawn in 3D, `Draws3D`: the hand): every test rollout's replayed
  path of the traced point (the cylinder's centre) from above and from the side, each step in
  the colour of its controller, beside the static world (table outline, goal and its tolerance).
A domain that draws itself neither way gets mmd.png only.
- benchmark.png, when RUN_DIR holds benchmark.json (a list of {algo, success_rate,
  generation_time_s, training_time_s, oracle_calls}): success rate and generation time per algorithm.
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a checkout

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from toil.cli import fail  # noqa: E402
from toil.recording import (ANOMALY_RGB, COVERED_RGB, ORACLE_RGB, Scene2D, Scene3D,  # noqa: E402
                            controller_colors, controller_order, replay_decisions, rollout_segments,
                            scene_for)
from toil.types import Rollout  # noqa: E402

ANOMALY, COVERED, NAVY = (np.array(c) / 255 for c in (ANOMALY_RGB, COVERED_RGB, ORACLE_RGB))


# -- loading a run -------------------------------------------------------------------------------
def load_rollouts(path: Path) -> list[Rollout]:
    """The rows of rollouts.npz as Rollout records (the file's keys are the contract)."""
    with np.load(path, allow_pickle=False) as z:
        cols = {k: z[k] for k in ("states", "controls", "durations", "selected", "covered", "success",
                                  "outcome", "n_steps", "control_time_s", "params", "condition")}
    return [Rollout(states=cols["states"][i], controls=cols["controls"][i], durations=cols["durations"][i],
                    selected=cols["selected"][i], covered=cols["covered"][i], success=bool(cols["success"][i]),
                    outcome=str(cols["outcome"][i]), n_steps=int(cols["n_steps"][i]),
                    control_time_s=float(cols["control_time_s"][i]), params=cols["params"][i],
                    condition=cols["condition"][i]) for i in range(len(cols["states"]))]


def load_run(run_dir: Path):
    """(config, domain, test rollouts, generator or None) of a scripts/train.py run directory."""
    from omegaconf import OmegaConf

    from toil.cli import build_domain
    from toil.generator import TrajectoryGenerator

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    domain = build_domain(cfg)
    rollouts = load_rollouts(run_dir / "rollouts.npz")
    gen_path = run_dir / "generator.npz"
    generator = TrajectoryGenerator.load(gen_path, domain) if gen_path.is_file() else None
    return cfg, domain, rollouts, generator


# -- Figure 1 ------------------------------------------------------------------------------------
def world_shapes(domain) -> list[tuple[str, str, np.ndarray, np.ndarray | None, tuple]]:
    """(name, kind, points (m, 2), radii (m,) or None, rgb) of every static 2-D primitive: kind
    "points" (a point with a radius is a disk) or "strip" (a polyline)."""
    shapes = []
    for name, prim in domain.world_2d().items():
        fixed = prim["fixed"]
        rgb = tuple(np.asarray((fixed.get("colors") or [(128, 128, 128)])[0], float) / 255)
        if prim["type"] == "Points2D":
            pts = np.atleast_2d(np.asarray(fixed["positions"], float))
            radii = fixed.get("radii")
            radii = None if radii is None else np.broadcast_to(np.asarray(radii, float), (len(pts),))
            shapes.append((name, "points", pts, radii, rgb))
        else:
            shapes += [(name, "strip", np.asarray(strip, float), None, rgb) for strip in fixed["strips"]]
    return shapes


def draw_layout(ax, domain):
    """The domain's static world: points with a radius as disks, the start as a triangle."""
    for name, kind, pts, radii, rgb in world_shapes(domain):
        if kind == "strip":
            ax.plot(pts[:, 0], pts[:, 1], color=rgb, lw=1.0)
        elif name == "start":
            ax.plot(*pts[0], marker="^", color="k", ms=9, zorder=5)
        elif radii is not None:
            for (x, y), r in zip(pts, radii):
                ax.add_patch(Circle((x, y), r, color=rgb, alpha=0.85, lw=0))
        else:
            ax.scatter(pts[:, 0], pts[:, 1], color=rgb, s=12, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")


def draw_path_by_controller(ax, scene, rollout, colors, lw=1.6, alpha=1.0):
    """Each step's fine path in the colour of the controller that produced it (navy: no controller)."""
    segments = rollout_segments(scene, rollout)
    seg_colors = [colors[k] if k >= 0 else NAVY for k in rollout.selected[:rollout.n_steps]]
    ax.add_collection(LineCollection(segments, colors=seg_colors, linewidths=lw, alpha=alpha, zorder=3))


def mark_anomalies(ax, scene, rollout, size=28, label=None):
    n = rollout.n_steps
    bad = ~rollout.covered[:n] & (rollout.selected[:n] >= 0)
    xy = scene.points(rollout.states[:n])[bad] if bad.any() else np.zeros((0, 2))
    ax.scatter(xy[:, 0], xy[:, 1], s=size, color=ANOMALY, zorder=6, label=label, edgecolors="none")


def most_telling(rollouts) -> int:
    """The test path that shows the MMD test best: as many covered as anomalous states, then most anomalous."""
    def key(i):
        r = rollouts[i]
        used = r.selected[:r.n_steps] >= 0
        covered, anomalous = int(np.sum(r.covered[:r.n_steps] & used)), int(np.sum(~r.covered[:r.n_steps] & used))
        return min(covered, anomalous), anomalous, -i
    return max(range(len(rollouts)), key=key)


def nearest_training_trajectory(generator, condition):
    initial = [c.trajectory for c in generator.controllers if c.origin.get("reason", "initial") == "initial"]
    initial = initial or [c.trajectory for c in generator.controllers]
    return initial[int(np.argmin([np.linalg.norm(t.condition - condition) for t in initial]))]


def panel_anomalies(ax, scene, rollout, generator, index):
    """(b): one test path, its states blue when covered and magenta when anomalous."""
    n = rollout.n_steps
    fine = scene.plan_xy(rollout.states[0], rollout.controls[:n], rollout.durations[:n], rollout.params)
    ax.plot(fine[:, 0], fine[:, 1], color="0.35", lw=1.2, zorder=3, label="TOIL path" if generator else "path")
    if generator is not None:
        ref = nearest_training_trajectory(generator, rollout.condition)
        ref_xy = scene.plan_xy(ref.states[0], ref.controls, ref.durations, ref.params)
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], color=NAVY, lw=1.0, ls="--", zorder=4,
                label=f"oracle (training, condition {_condition(ref.condition)})")
        covered = rollout.covered[:n]
        xy = scene.points(rollout.states[:n])
        ax.scatter(xy[covered, 0], xy[covered, 1], s=16, color=COVERED, zorder=5, label="covered")
        mark_anomalies(ax, scene, rollout, label="anomalous")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), fontsize=7, ncol=2, frameon=False)
    what = "anomalous states in magenta" if generator is not None else "the executed plan"
    ax.set_title(f"(b) test {index} (condition {_condition(rollout.condition)}, {rollout.outcome}):\n{what}",
                 fontsize=9)


def panel_controllers(ax, scene, rollouts, generator, colors):
    """(c): training trajectories and all test paths, coloured by controller."""
    if generator is not None:
        for k, c in enumerate(generator.controllers):
            t = c.trajectory
            xy = scene.plan_xy(t.states[0], t.controls, t.durations, t.params)
            ax.plot(xy[:, 0], xy[:, 1], color=colors[k], lw=0.6, alpha=0.45, zorder=2)
    for r in rollouts:
        draw_path_by_controller(ax, scene, r, colors, lw=1.2, alpha=0.9)
        mark_anomalies(ax, scene, r, size=6)
    title = (f"(c) {len(rollouts)} test paths, coloured by the selected\ncontroller; "
             f"{len(generator)} training trajectories (thin)") if generator is not None else \
        f"(c) {len(rollouts)} oracle plans, executed"
    ax.set_title(title, fontsize=9)


def _condition(c) -> str:
    return ", ".join(f"{v:.2f}" for v in np.ravel(c))


def world_extent(domain, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """(lows, highs) along one axis of every static shape (a disk's edge included)."""
    lows, highs = [], []
    for _, _, pts, radii, _ in world_shapes(domain):
        r = 0.0 if radii is None else radii
        lows.append(pts[:, axis] - r)
        highs.append(pts[:, axis] + r)
    return np.concatenate(lows), np.concatenate(highs)


def extent(domain, paths, axis: int, margin: float) -> tuple[float, float]:
    """The range of the layout and of the given (m, 2) paths along one axis, with a margin."""
    lows, highs = world_extent(domain, axis)
    lo = min([lows.min()] + [p[:, axis].min() for p in paths])
    hi = max([highs.max()] + [p[:, axis].max() for p in paths])
    return lo - margin, hi + margin


def figure1(run_dir: Path, cfg, domain, rollouts, generator) -> Path:
    scene = Scene2D(domain)
    colors = controller_colors(generator) / 255.0
    index = most_telling(rollouts)
    all_paths = [seg for r in rollouts for seg in rollout_segments(scene, r)]
    (x_lo, x_hi), (y_lo, y_hi) = extent(domain, all_paths, 0, 0.0), extent(domain, all_paths, 1, 0.0)
    margin = 0.05 * max(x_hi - x_lo, y_hi - y_lo)  # a twentieth of the drawing's larger side
    y_range = (y_lo - margin, y_hi + margin)
    height = y_range[1] - y_range[0]
    if x_hi - x_lo > y_hi - y_lo:  # a wide scene: the three panels one above the other, same extent
        extents = [(x_lo - margin, x_hi + margin)] * 3
        width = extents[0][1] - extents[0][0]
        fig, axes = plt.subplots(3, 1, figsize=(9.0, 3 * 9.0 * height / width + 2.5), layout="constrained")
    else:  # a tall one: side by side, each as wide as what it shows
        extents = [extent(domain, [], 0, margin), extent(domain, rollout_segments(scene, rollouts[index]), 0, margin),
                   extent(domain, all_paths, 0, margin)]
        widths = [hi - lo for lo, hi in extents]
        # equal aspect: size the figure to the data so the panels fill it (5.8 in of plot height)
        width_in = 5.8 * sum(widths) / height + 3.5
        fig, axes = plt.subplots(1, 3, figsize=(width_in, 7.2), width_ratios=widths, layout="constrained")
    draw_layout(axes[0], domain)
    axes[0].set_title(f"(a) layout: start (black triangle),\n{', '.join(n for n in domain.world_2d() if n != 'start')}",
                      fontsize=9)
    for ax in axes[1:]:
        draw_layout(ax, domain)
    panel_anomalies(axes[1], scene, rollouts[index], generator, index)
    panel_controllers(axes[2], scene, rollouts, generator, colors)
    for ax, (lo, hi) in zip(axes, extents):
        ax.set_xlim(lo, hi)
        ax.set_ylim(*y_range)
    if generator is not None:
        controller_colorbar(fig, axes[2], generator, colors)
    m = _metrics(run_dir)
    calls = (f"{m['online_oracle_calls']} online oracle calls" if m.get("online_oracle_calls")
             else f"{m.get('oracle_calls', '?')} oracle calls")
    fig.suptitle(f"{cfg.algo.name}/{m.get('learner') or '-'} on {domain.name}: success "
                 f"{m.get('success_rate', float('nan')):.2f} on {len(rollouts)} test instances, {calls}", fontsize=10)
    out = run_dir / "figure1.png"
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return out


def controller_colorbar(fig, ax, generator, colors):
    """One bin per controller, in the order of their training condition (the colour order)."""
    order = controller_order(generator)
    K = len(order)
    sm = plt.cm.ScalarMappable(cmap=ListedColormap(colors[order]), norm=plt.Normalize(-0.5, K - 0.5))
    bar = fig.colorbar(sm, ax=ax, fraction=0.05, pad=0.02)
    ticks = np.unique(np.linspace(0, K - 1, min(K, 8)).round().astype(int))
    bar.set_ticks(ticks, labels=[f"#{order[t]}: {generator.controllers[order[t]].trajectory.condition[0]:.1f}"
                                 for t in ticks], fontsize=7)
    bar.set_label("selected controller (#index: its training condition, first component)", fontsize=8)


def mmd_plot(run_dir: Path, rollouts, generator) -> Path:
    """The MMD test of Algorithm 2 along one test path: selected controller's MMD vs its threshold."""
    index = most_telling(rollouts)
    d = replay_decisions(generator, rollouts[index])
    steps = np.arange(len(d.selected))
    picked = d.scores[steps, d.selected]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(steps, picked, color="k", marker="o", ms=3, lw=1, label="MMD of the selected controller")
    ax.plot(steps, d.thresholds[d.selected], color=COVERED, ls="--", lw=1, label="its threshold (max MMD of its data)")
    ax.plot(steps, d.scores.min(axis=1), color="0.6", lw=1, label="least MMD over all controllers")
    bad = ~d.covered
    ax.scatter(steps[bad], picked[bad], color=ANOMALY, s=30, zorder=5, label="anomalous (none covers)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("step")
    ax.set_ylabel("MMD")
    ax.set_title(f"test {index}: MMD test per step ({len(generator)} controllers)", fontsize=9)
    ax.legend(fontsize=7)
    out = run_dir / "mmd.png"
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return out


# -- a domain drawn in 3D (the hand) ------------------------------------------------------------
def paths_plot(run_dir: Path, domain, rollouts, generator) -> Path:
    """Top (x, y) and side (x, z) views of every test rollout's replayed traced point."""
    scene = Scene3D(domain)
    colors = controller_colors(generator) / 255.0
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    drawn = []
    for r in rollouts:
        n = r.n_steps
        if n == 0:
            continue
        replay = scene.replay(r)
        xyz, knots = scene.points(replay.states, r.params), scene.points(r.states[:n + 1], r.params)
        sim_time = np.concatenate([[0.0], np.cumsum(r.durations[:n])])
        for t in range(n):
            inside = (replay.times > sim_time[t]) & (replay.times < sim_time[t + 1])
            seg = np.vstack([knots[t], xyz[inside], knots[t + 1]])
            k = r.selected[t]
            color = colors[k] if k >= 0 and len(colors) else NAVY
            for ax, (a, b) in zip(axes, ((0, 1), (0, 2))):
                ax.plot(seg[:, a], seg[:, b], color=color, lw=1.2)
        drawn.append(xyz)
        if r.outcome != "goal":
            for ax, (a, b) in zip(axes, ((0, 1), (0, 2))):
                ax.plot(*xyz[-1, [a, b]], marker="x", color=ANOMALY, ms=7, mew=2, zorder=5)
    for prim in domain.world_3d().values():  # the static world: outlines as lines, points as dots
        fixed = prim.get("fixed", {})
        rgb = np.asarray(fixed.get("colors", [(128, 128, 128)])[0], float) / 255
        for ax, (a, b) in zip(axes, ((0, 1), (0, 2))):
            for strip in fixed.get("strips", []):
                strip = np.asarray(strip, float)
                ax.plot(strip[:, a], strip[:, b], color=rgb, lw=0.8)
            for pt in fixed.get("positions", []):
                ax.plot(pt[a], pt[b], marker="o", color=rgb, ms=5)
    if drawn:
        every = np.vstack(drawn)
        lo, hi = every.min(axis=0) - 0.05, every.max(axis=0) + 0.05
        axes[0].set_xlim(lo[0], hi[0])
        axes[0].set_ylim(lo[1], hi[1])
        axes[1].set_xlim(lo[0], hi[0])
        axes[1].set_ylim(-0.01, hi[2] + 0.05)
    for ax, (x, y) in zip(axes, (("x", "y"), ("x", "z"))):
        ax.set_aspect("equal")
        ax.set_xlabel(f"{x} (m)")
        ax.set_ylabel(f"{y} (m)")
    n_goal = sum(r.outcome == "goal" for r in rollouts)
    axes[0].set_title(f"from above: {len(rollouts)} test paths of the {scene.trace}, {n_goal} at the goal "
                      "(x: other outcomes)", fontsize=9)
    axes[1].set_title("from the side, each step in its controller's colour (navy: none)", fontsize=9)
    out = run_dir / "paths.png"
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return out


# -- benchmark -----------------------------------------------------------------------------------
def group_by_algo(rows: list[dict]) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(str(row["algo"]), []).append(row)
    return groups


def _mean(rows, key):
    values = [float(r[key]) for r in rows if r.get(key) is not None]
    return float(np.mean(values)) if values else float("nan")


def benchmark_plot(run_dir: Path) -> Path:
    rows = json.loads((run_dir / "benchmark.json").read_text())
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) and "algo" in r for r in rows):
        fail(f"invalid {run_dir / 'benchmark.json'}: expected a non-empty list of objects with 'algo'")
    groups = group_by_algo(rows)
    names = list(groups)
    x = np.arange(len(names))
    fig, (ax_s, ax_t) = plt.subplots(1, 2, figsize=(max(7, 1.6 * len(names) + 3), 3.6), layout="constrained")
    success = [_mean(groups[n], "success_rate") for n in names]
    ax_s.bar(x, success, color="0.75", edgecolor="k")
    for i, n in enumerate(names):  # every run (seed) as a dot over its algorithm's mean
        ax_s.scatter(np.full(len(groups[n]), i), [r["success_rate"] for r in groups[n]], color="k", s=12, zorder=3)
        calls, online = _mean(groups[n], "oracle_calls"), _mean(groups[n], "online_oracle_calls")
        label = f"{online:.0f} online calls" if online > 0 else f"{calls:.0f} calls"
        ax_s.text(i, min(success[i], 1.0) + 0.03, label, ha="center", fontsize=7)
    ax_s.set_ylim(0, 1.15)
    ax_s.set_ylabel("success rate")
    ax_s.set_title("success rate (bar: mean, dots: runs)", fontsize=9)
    gen_ms = [1e3 * _mean(groups[n], "generation_time_s") for n in names]
    ax_t.bar(x, gen_ms, color="0.75", edgecolor="k")
    ax_t.set_yscale("log")
    ax_t.set_ylabel("generation time per trajectory (ms)")
    ax_t.set_title("online generation time (log scale)", fontsize=9)
    for ax in (ax_s, ax_t):
        ax.set_xticks(x, names, rotation=20, fontsize=8)
    out = run_dir / "benchmark.png"
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return out


def _metrics(run_dir: Path) -> dict:
    path = run_dir / "metrics.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def main(argv: list[str]) -> list[Path]:
    if len(argv) != 1:
        fail("usage: python scripts/plot.py RUN_DIR")
    run_dir = Path(argv[0])
    if not run_dir.is_dir():
        fail(f"invalid RUN_DIR={str(run_dir)!r}: not a directory")
    written = []
    if (run_dir / "benchmark.json").is_file():
        written.append(benchmark_plot(run_dir))
    if (run_dir / ".hydra" / "config.yaml").is_file() and (run_dir / "rollouts.npz").is_file():
        cfg, domain, rollouts, generator = load_run(run_dir)
        scene = scene_for(domain)
        if isinstance(scene, Scene2D):
            written.append(figure1(run_dir, cfg, domain, rollouts, generator))
        elif isinstance(scene, Scene3D):
            written.append(paths_plot(run_dir, domain, rollouts, generator))
        if generator is not None:
            written.append(mmd_plot(run_dir, rollouts, generator))
    if not written:
        fail(f"invalid RUN_DIR={str(run_dir)!r}: no benchmark.json, and no train.py run (.hydra/config.yaml "
             "+ rollouts.npz) there")
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
