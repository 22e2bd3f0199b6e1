"""User-facing errors: one line naming the key, the bad value and what is valid."""

from __future__ import annotations

import math
import sys


class ConfigError(ValueError):
    """A configuration value a user can fix. The CLI prints it on one line and exits 2."""

    def __init__(self, key: str, value, valid: str):
        self.key, self.value, self.valid = key, value, valid
        super().__init__(f"invalid {key}={value!r}: {valid}")


def check_number(key: str, value, low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
                 high_open: bool = False, parse: bool = False, unit: str = "") -> float:
    """`value` as a float when it is a finite number from `low` to `high` (an end left out where
    `low_open` / `high_open`), else ConfigError(key, value, the range in words, then `unit`). A bool
    is never a number; `parse` also takes what float() reads (a numeric string), else int and float only."""
    number = math.nan
    if not isinstance(value, bool) and (parse or isinstance(value, (int, float))):
        try:
            number = float(value)
        except (TypeError, ValueError, OverflowError):
            pass
    above = number > low if low_open else number >= low
    below = number < high if high_open else number <= high
    if not (math.isfinite(number) and above and below):
        raise ConfigError(key, value, f"expected {number_range(low, high, low_open, high_open)}"
                                      + (f" {unit}" if unit else ""))
    return number


def check_int(key: str, value, low: int, extra: str = "") -> int:
    """`value` when it is an integer >= `low` (a bool is not), else ConfigError(key, value, the
    bound, then `extra`)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(key, value, f"expected an integer >= {low}" + (f" {extra}" if extra else ""))
    return value


def check_keys(key: str, node, valid) -> dict:
    """`node` when it is a mapping whose keys are all in `valid`, else ConfigError naming the
    mapping or the unknown key, with the valid keys."""
    valid = list(valid)
    if not isinstance(node, dict):
        raise ConfigError(key, node, f"expected a mapping of {', '.join(valid)}")
    for name in node:
        if name not in valid:
            raise ConfigError(f"{key}.{name}", node[name], f"unknown key; valid keys are {', '.join(valid)}")
    return node


def number_range(low: float, high: float, low_open: bool, high_open: bool) -> str:
    if math.isinf(low) and math.isinf(high):
        return "a finite number"
    if math.isinf(high):
        if low == 0:
            return "a positive number" if low_open else "a non-negative number"
        return f"a number {'>' if low_open else '>='} {low:g}"
    if math.isinf(low):
        return f"a number {'<' if high_open else '<='} {high:g}"
    return f"a number in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


class GeneratorFileError(ValueError):
    """A saved generator that cannot be loaded safely (truncated, tampered, wrong version)."""


def fail(message: str, code: int = 2):
    """A user error: one line on stderr, no traceback, a non-zero exit."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)
