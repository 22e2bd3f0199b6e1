"""Progress of the long phases: count, rate and ETA, on a terminal or in a log.

    with Progress("initial oracle calls", total=len(specs)) as bar:
        for spec in specs:
            ...
            bar.advance()

On a terminal (stderr is a tty) a phase is a live tqdm bar (count, rate, elapsed and ETA),
redrawn at most ten times a second, removed when the phase ends and its final line put in the
log. Anywhere else (a log file, a
pipe, CI) it is plain log lines: one when the phase starts, then one whenever another 10%
is done or 10 s have passed since the last line, and one when it ends, so a log shows a
long phase from its first seconds without a line per item. Lines go to the `toil.progress`
logger (train.log under Hydra), or to stderr where logging is not configured.

`TOIL_PROGRESS=plain|live|off` forces a mode (tests use plain). Nested phases (oracle
calls inside a coverage pass) stack their bars, one line each.

Why tqdm and not rich: a bar is all we draw, and tqdm draws it on stderr beside Hydra's own
logging without taking the terminal over (rich's live display wants every log line routed
through its console), with `smoothing=0` its rate and ETA are the phase's average (the same
numbers the plain lines give), and it is one small pure-Python package. The plain lines stay
our own: tqdm redraws a bar with carriage returns, which a log file cannot hold.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time

log = logging.getLogger("toil.progress")
MODES = ("auto", "plain", "live", "off")
_live_stack: list["Progress"] = []


def _mode() -> str:
    mode = os.environ.get("TOIL_PROGRESS", "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"invalid TOIL_PROGRESS={mode!r}: valid modes are {', '.join(MODES)}")
    if mode == "auto":
        stream = sys.stderr
        return "live" if stream is not None and hasattr(stream, "isatty") and stream.isatty() else "plain"
    return mode


def format_duration(seconds: float) -> str:
    """12 s, 3 min 05 s, 1 h 02 min."""
    s = int(round(max(seconds, 0.0)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def emit(line: str):
    """One plain progress line: to the log where logging is configured, else to stderr."""
    if log.hasHandlers():
        log.info(line)
    else:
        print(line, file=sys.stderr, flush=True)


class Progress:
    """One phase of `total` items (None: unknown; then no percentage and no ETA).

    `every_fraction` / `every_s`: the plain-line throttle. `min_total`: a phase with fewer
    items than this shows nothing (one oracle call is not a phase). `clock` is injectable for
    tests."""

    def __init__(self, label: str, total: int | None = None, *, unit: str = "", every_fraction: float = 0.1,
                 every_s: float = 10.0, min_total: int = 1, mode: str | None = None, clock=time.monotonic):
        if total is not None and (isinstance(total, bool) or int(total) < 0):
            raise ValueError(f"invalid total={total!r}: expected None or an integer >= 0")
        self.label, self.total, self.unit = label, None if total is None else int(total), unit
        self.every_fraction, self.every_s = float(every_fraction), float(every_s)
        self.clock = clock
        self.mode = mode or _mode()
        if self.total is not None and self.total < min_total:
            self.mode = "off"
        self.done = 0
        self.detail = ""
        self.started = self._last_time = None
        self._bar = None  # the live mode's tqdm bar
        self._ended = threading.Event()  # stops the heartbeat thread
        self._last_done = 0
        self.closed = False

    # -- the numbers ---------------------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        return 0.0 if self.started is None else self.clock() - self.started

    @property
    def rate(self) -> float | None:
        """Items per second so far (None before the first item)."""
        elapsed = self.elapsed_s
        return self.done / elapsed if self.done and elapsed > 0 else None

    @property
    def eta_s(self) -> float | None:
        rate = self.rate
        if self.total is None or rate is None:
            return None
        return max(self.total - self.done, 0) / rate

    def line(self, final: bool = False) -> str:
        unit = f" {self.unit}" if self.unit else ""
        count = f"{self.done}/{self.total}{unit}" if self.total is not None else f"{self.done}{unit}"
        parts = [f"{self.label}: {count}"]
        if self.total and not final:
            parts[0] += f" ({100 * self.done / self.total:.0f}%)"
        rate = self.rate
        if final:
            parts.append(f"done in {format_duration(self.elapsed_s)}")
        if rate is not None:
            parts.append(f"{rate:.2f}/s" if rate < 10 else f"{rate:.0f}/s")
        if not final:
            eta = self.eta_s
            if eta is not None:
                parts.append(f"ETA {format_duration(eta)}")
            parts.append(f"elapsed {format_duration(self.elapsed_s)}")
        if self.detail:
            parts.append(self.detail)
        return ", ".join(parts)

    # -- the phase -----------------------------------------------------------------------------
    def start(self) -> "Progress":
        if self.started is not None:
            return self
        self.started = self._last_time = self.clock()
        if self.mode == "plain":
            emit(self.line() + (" started" if self.done == 0 else ""))
        elif self.mode == "live":
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=self.label, unit=f" {self.unit}" if self.unit else "it",
                             initial=self.done, file=sys.stderr, leave=False, position=len(_live_stack),
                             mininterval=0.1, smoothing=0, dynamic_ncols=True)
            _live_stack.append(self)
        if self.mode != "off" and self.clock is time.monotonic:  # an injected clock (tests): no thread
            self._heartbeat = threading.Thread(target=self._beat, name=f"progress: {self.label}", daemon=True)
            self._heartbeat.start()
        return self

    def _beat(self):
        """While the phase is open, the line again whenever `every_s` passed without one (one
        item can take minutes: a coverage pass's rollout, a solve); on a terminal the bar's
        elapsed time is redrawn every second."""
        interval = 1.0 if self.mode == "live" else min(self.every_s / 2, 1.0)
        while not self._ended.wait(interval):
            if self.mode == "live":
                bar = self._bar
                if bar is not None:
                    bar.refresh()
            elif self.clock() - self._last_time >= self.every_s - interval:  # checked every `interval`: no gap over every_s
                self._last_time = self.clock()
                emit(self.line() + f", on item {self.done + 1}")

    def advance(self, n: int = 1, detail: str | None = None):
        """`n` more items done; `detail` (e.g. "pass 2") is shown beside the numbers."""
        if self.started is None:
            self.start()
        self.done += int(n)
        if detail is not None:
            self.detail = detail
        if self.mode == "plain":
            now = self.clock()
            step = self.every_fraction * self.total if self.total else float("inf")
            if self.done - self._last_done >= max(step, 1e-12) or now - self._last_time >= self.every_s:
                if self.total is None or self.done < self.total:  # the last one is the final line
                    emit(self.line())
                self._last_done, self._last_time = self.done, now
        elif self.mode == "live":
            if detail is not None:
                self._bar.set_postfix_str(detail, refresh=False)
            self._bar.update(int(n))

    def _end_bar(self):
        self._ended.set()
        if self in _live_stack:
            _live_stack.remove(self)
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def close(self):
        if self.closed:
            return
        self.closed = True
        self._ended.set()
        if self.started is None:
            self.started = self.clock()
        if self.mode == "live":
            self._end_bar()
            if log.hasHandlers():  # the final line in the log; the terminal gets it from the console handler
                log.info(self.line(final=True))
            else:
                print(self.line(final=True), file=sys.stderr, flush=True)
        elif self.mode == "plain":
            emit(self.line(final=True))

    def iterate(self, items):
        """Yield each item, one advance after each; the phase closes when the items run out."""
        with self:
            for item in items:
                yield item
                self.advance()

    def __enter__(self) -> "Progress":
        return self.start()

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:  # an interrupted phase: say how far it got, not "done"
            self.closed = True
            self._ended.set()
            self._end_bar()
            if self.mode != "off":
                emit(f"{self.label}: stopped at {self.done}" + (f"/{self.total}" if self.total is not None else ""))
        return False
