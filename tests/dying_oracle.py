"""Oracles that kill their worker process, for tests of the process backend."""

import os
from pathlib import Path

from toil.types import OracleFailure


class DyingOracle:
    """Kills its process on the first call (marker file absent), then answers normally."""

    def __init__(self, marker: str, always: bool = False, domain=None):
        self.marker, self.always = Path(marker), always

    def solve(self, x0, task, rng=None):
        if self.always or not self.marker.exists():
            self.marker.touch()
            os._exit(1)
        return OracleFailure(reason=f"survived with x0={[float(v) for v in x0]}")
