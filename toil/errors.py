"""User-facing errors: one line naming the key, the bad value and what is valid."""

from __future__ import annotations

import sys


class ConfigError(ValueError):
    """A configuration value a user can fix. The CLI prints it on one line and exits 2."""

    def __init__(self, key: str, value, valid: str):
        self.key, self.value, self.valid = key, value, valid
        super().__init__(f"invalid {key}={value!r}: {valid}")


class GeneratorFileError(ValueError):
    """A saved generator that cannot be loaded safely (truncated, tampered, wrong version)."""


def fail(message: str, code: int = 2):
    """A user error: one line on stderr, no traceback, a non-zero exit."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)
