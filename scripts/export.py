#!/usr/bin/env python
"""Export a trained generator for deployment: DIR/generator.onnx (docs/neural.md).

    python scripts/export.py run_dir=DIR [out=FILE] [check=true|false]

The graph is the selection rule (Algorithm 2, or the stateful variant) and the control, in
float64: inputs `state` (B, state_dim), `condition` (B, condition_dim) and, for a stateful rule
(the hand's sticky / progress / knot_query / nearest-knot fallback), the per-episode state
`memory_index`, `memory_knot` (B,) int64; outputs `control` (B, control_dim), `duration` (B,),
`controller`, `knot` (B,) int64 (the next per-episode state) and `covered` (B,) bool. It also
writes DIR/generator_usage.py, a short example that runs the file with onnxruntime alone.
With check=true (the default) the file is loaded in a fresh onnxruntime session and stepped
along every test rollout of the run (rollouts.npz) beside `TrajectoryGenerator.act`; a control
or duration difference above 1e-6, or any controller or knot mismatch, exits 1. A generator
the graph cannot represent (identify, recovery plans, a start rating) is refused with the
reason, exit 2. Needs `pip install -e ".[export]"`.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a checkout

TOLERANCE = 1e-6


def _bool(text: str) -> bool:
    if text.lower() in ("true", "1", "yes"):
        return True
    if text.lower() in ("false", "0", "no"):
        return False
    raise ValueError(text)


_bool.__name__ = "true or false"


def main(argv) -> int:
    from toil.cli import build_domain, fail, parse_key_values
    from toil.errors import ConfigError, GeneratorFileError

    args = parse_key_values(argv, {"run_dir": Path, "out": Path, "check": _bool})
    if "run_dir" not in args:
        fail("missing run_dir=DIR (a directory written by scripts/train.py)")
    run_dir = args["run_dir"]
    cfg_path = run_dir / ".hydra" / "config.yaml"
    if not cfg_path.is_file() or not (run_dir / "generator.npz").is_file():
        fail(f"invalid run_dir={str(run_dir)!r}: expected .hydra/config.yaml and generator.npz there "
             "(a scripts/train.py run of algo=toil)")
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as exc:
        fail(f"export needs onnx and onnxruntime ({exc}): pip install -e \".[export]\"")
    from toil.export import ExportError, export_onnx, onnx_session, parity, rollout_episodes, write_usage
    from toil.generator import TrajectoryGenerator

    from toil.run_config import load_run_config

    try:
        cfg = load_run_config(cfg_path)  # another's file: only our targets are built (toil/run_config.py)
        domain = build_domain(cfg)
        generator = TrajectoryGenerator.load(run_dir / "generator.npz", domain)
        out = args.get("out", run_dir / "generator.onnx")
        export_onnx(generator, out)
    except (ConfigError, GeneratorFileError, ExportError) as exc:
        fail(str(exc))
    usage = write_usage(generator, out)
    print(f"wrote {out} ({Path(out).stat().st_size / 1e3:.0f} kB): {len(generator)} controllers, "
          f"learner {generator.spec.name}, detector {generator.selector.kind}"
          f"{', stateful rule' if generator.rule.stateful else ''}; usage example {usage}")
    if not args.get("check", True):
        return 0
    rollouts = run_dir / "rollouts.npz"
    if not rollouts.is_file():
        print(f"no {rollouts}: parity not checked")
        return 0
    result = parity(generator, onnx_session(out), rollout_episodes(rollouts))  # a fresh session on the file
    worst = max(result["max_abs_control"], result["max_abs_duration"])
    ok = worst <= TOLERANCE and result["controller_mismatches"] == 0
    print(f"parity on {result['n_states']} steps of {result['n_episodes']} test rollouts: max |control| diff "
          f"{result['max_abs_control']:.2e}, "
          f"max |duration| diff {result['max_abs_duration']:.2e}, controller mismatches "
          f"{result['controller_mismatches']} -> {'ok' if ok else 'FAILED'} (tolerance {TOLERANCE:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
