"""domain=mjcf's config records (`domain=mjcf`, `oracle=mjcf`), checked before the run directory
exists (toil/config_schema.py finds them here from the `_target_`). The task file itself is read
by `domains.mjcf.task.parse_task` (no mujoco import) in the same check, so a bad task key is one
line before anything heavy; the names it gives (joints, sites, bodies, geoms) are checked
against the compiled model when the domain is built."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

from pydantic import Field, model_validator

from toil.config_schema import Count, Positive, PositiveInt, Schema


class MjcfConfig(Schema):
    target: str = Field(alias="_target_")
    task: dict = None
    task_dir: Optional[str] = None
    feedback_eps: Positive = None

    @model_validator(mode="after")
    def _task_file(self):
        if self.task is not None:
            from domains.mjcf.task import TASK_DIR, parse_task  # no mujoco import

            parse_task(self.task, Path(self.task_dir) if self.task_dir else TASK_DIR)
        return self


class MjcfOracleConfig(Schema):
    target: str = Field(alias="_target_")
    n_knots: Optional[Annotated[int, Field(ge=2)]] = None
    cem_samples: Annotated[int, Field(ge=2)] = None
    cem_elites: PositiveInt = None
    cem_iterations: Count = None
    cem_std: Positive = None
    ilqr_iterations: Count = None
    ilqr_tolerance: Annotated[float, Field(ge=0)] = None
    n_restarts: Count = None
    mu_init: Positive = None
    saturation_weight: Annotated[float, Field(ge=0)] = None


SCHEMAS = {"domains.mjcf.domain.MjcfDomain": MjcfConfig, "domains.mjcf.oracle.MjcfOracle": MjcfOracleConfig}
