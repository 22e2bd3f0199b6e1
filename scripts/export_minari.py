#!/usr/bin/env python
"""A run's oracle answers as a Minari dataset (toil/envs/minari_export.py, docs/interop.md).

    python scripts/export_minari.py run_dir=DIR [dataset_id=toil/airplane-observable/oracle-v0] [data_format=arrow]

Written under MINARI_DATASETS_PATH (Minari's default: ~/.minari/datasets); load it back with
`minari.load_dataset(dataset_id)`. Needs the interop extra.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from toil.cli import fail, parse_key_values  # noqa: E402
from toil.errors import ConfigError  # noqa: E402


def main(argv: list[str]):
    args = parse_key_values(argv, {"run_dir": Path, "dataset_id": str, "data_format": str})
    if "run_dir" not in args:
        fail("missing run_dir=DIR (a directory written by scripts/train.py)")
    if args.get("data_format", "arrow") not in ("arrow", "hdf5"):
        fail(f"invalid data_format={args['data_format']!r}: valid are arrow, hdf5")
    try:
        from toil.envs.minari_export import export_oracle_dataset
    except ImportError as exc:
        fail(f"the Minari export needs the interop extra (pip install -e '.[interop]'): {exc}")
    try:
        dataset = export_oracle_dataset(args["run_dir"], args.get("dataset_id"), args.get("data_format", "arrow"))
    except ConfigError as exc:
        fail(str(exc))
    print(f"{dataset.spec.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps "
          f"-> {dataset.spec.data_path}")


if __name__ == "__main__":
    main(sys.argv[1:])
