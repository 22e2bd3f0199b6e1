#!/usr/bin/env python
"""Train a TOIL generator (or run a baseline) and evaluate it on held-out tasks.

    python scripts/train.py [hydra overrides], e.g. learner=rf domain.goal_radius=3
    python scripts/train.py resume=DIR     # continue an interrupted run; saved oracle calls are not redone

Ctrl-C (or SIGTERM) stops it after saving what is done and prints the resume command; a
second Ctrl-C stops at once. A run directory has one writer at a time (toil/runlock.py).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a checkout

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from toil.cli import CONF_DIR, check_overrides, claim_run_dir, resume_argv, train_main  # noqa: E402
from toil.interrupt import resume_command, stop_cleanly  # noqa: E402


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    return train_main(cfg, Path(HydraConfig.get().runtime.output_dir))["success_rate"]


if __name__ == "__main__":
    # Ctrl-C / SIGTERM: stop at the call in flight, one line, exit 130 / 143; twice: at once
    with stop_cleanly() as stop:
        sys.argv[1:] = resume_argv(sys.argv[1:])
        run_dir = check_overrides(sys.argv[1:])
        sys.argv[1:] = claim_run_dir(sys.argv[1:], run_dir)  # one writer per run directory
        stop.resume_hint = resume_command("scripts/train.py", run_dir) if run_dir else None
        main()
