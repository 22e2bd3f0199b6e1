#!/usr/bin/env python
"""Train a TOIL generator (or run a baseline) and evaluate it on held-out tasks.

    python scripts/train.py [hydra overrides], e.g. learner=rf domain.goal_radius=3
    python scripts/train.py resume=DIR     # continue an interrupted run; saved oracle calls are not redone
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a checkout

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from toil.cli import CONF_DIR, check_overrides, resume_argv, train_main  # noqa: E402


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    return train_main(cfg, Path(HydraConfig.get().runtime.output_dir))["success_rate"]


if __name__ == "__main__":
    sys.argv[1:] = resume_argv(sys.argv[1:])
    check_overrides(sys.argv[1:])
    main()
