"""Stopping a long run cleanly on Ctrl-C (SIGINT) or SIGTERM.

Why a flag of our own: CasADi's IPOPT interface polls Python's signal handlers during a solve
and, when one raises, ends the solve with a failed status (`NonIpopt_Exception_Thrown`) and
swallows the exception. With Python's default handler a Ctrl-C therefore only ends the one
IPOPT solve in flight, the oracle tries its next initial guess, and the interrupted call could
be recorded as "no plan found". So:

- the first signal only sets a flag; the `OracleLedger` checks it before and after every call
  and never records a call that was in flight when the flag was set;
- while a call is in flight (`abandonable()`), the signal also raises `Interrupted`, and an
  interval timer keeps raising it every few ms until the call is left: that ends the IPOPT
  solve (CasADi aborts on the raise) and then the oracle's own retry loop, in Python;
- a second signal exits at once (`os._exit`): everything already computed was saved when it
  was computed (temp file + rename), so nothing is lost by not unwinding.

Scripts wrap their main in `stop_cleanly()`, which installs the handlers and turns an
`Interrupted` into one line on stderr and exit code 128 + signal (130 for SIGINT, 143 for
SIGTERM).
"""

from __future__ import annotations

import os
import shlex
import signal
import sys
from dataclasses import dataclass, field

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_POLL_S = 0.02  # while a call is in flight after a stop: how often the stop is raised again


class Interrupted(KeyboardInterrupt):
    """A stop asked for by a signal. The ledger fills in how many calls were done and where
    they are saved, so the message can say so. A KeyboardInterrupt, so `except Exception`
    (an oracle turning its errors into failures) never swallows it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.calls: int | None = None
        self.directory = None

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class _DropCasadiInterruptWarnings:
    """sys.stderr while a stop unwinds. CasADi reports each IPOPT solve it ended on our raise
    with a warning line (`WARNING("KeyboardInterruptException")`), written piece by piece
    through sys.stderr; those lines are dropped, so a stop prints only its own one line."""

    _MARK = "KeyboardInterruptException"

    def __init__(self, stream):
        self.stream, self.pending = stream, ""

    def _casadi_line(self, text: str) -> bool:
        return text.startswith("CasADi - ") and self._MARK in text

    def write(self, text: str) -> int:
        *lines, self.pending = (self.pending + text).split("\n")
        for line in lines:
            if not self._casadi_line(line):
                self.stream.write(line + "\n")
        return len(text)

    def flush(self):
        if self.pending and not "CasADi - ".startswith(self.pending[:9]):  # not a CasADi line begun
            self.stream.write(self.pending)
            self.pending = ""
        self.stream.flush()

    def __getattr__(self, name):
        return getattr(self.stream, name)


@dataclass
class _StopState:
    signum: int | None = None  # the first stop signal received, if any
    anywhere: bool = False  # stop_cleanly(anywhere=True): raise wherever the signal lands
    previous: dict = field(default_factory=dict)  # handlers to restore on uninstall
    stderr: object = None  # sys.stderr before the CasADi warnings were filtered out


_STATE = _StopState()


def requested() -> int | None:
    """The stop signal received so far, or None."""
    return _STATE.signum


def check():
    """Raise `Interrupted` if a stop was asked for: call it where stopping loses nothing."""
    if _STATE.signum is not None:
        raise Interrupted(_STATE.signum)


def abandonable(fn, *args):
    """`fn(*args)` (one oracle call), which a stop may cut short: the caller then gets
    `Interrupted` and discards what was being computed. Raises at once if a stop was already
    asked for. A call, not a `with` block, so the handlers can tell from the stack alone
    whether a signal landed inside it (a counter could be left wrong by a raise landing in
    its own bookkeeping)."""
    check()
    return fn(*args)


def _where(frame) -> str:
    """'inside' (below an abandonable call), 'edge' (in the call's own frame or in this
    module: never raise there) or 'outside'."""
    if frame is None:
        return "outside"
    if frame.f_code is abandonable.__code__ or frame.f_code.co_filename == __file__:
        return "edge"
    while frame is not None:
        if frame.f_code is abandonable.__code__:
            return "inside"
        frame = frame.f_back
    return "outside"


def _should_raise(frame) -> bool:
    where = _where(frame)
    return where == "inside" or (_STATE.anywhere and where == "outside")


def _arm_timer():
    signal.setitimer(signal.ITIMER_REAL, _POLL_S, _POLL_S)


def _disarm_timer():
    signal.setitimer(signal.ITIMER_REAL, 0, 0)


def _on_stop_signal(signum, frame):
    if _STATE.signum is not None:  # the second one: no more unwinding, stop now
        os.write(2, f"\n{signal.Signals(signum).name} again: stopping now\n".encode())
        os._exit(128 + signum)
    _STATE.signum = signum
    if _STATE.anywhere or _where(frame) != "outside":
        _arm_timer()  # IPOPT swallows a raise; the timer raises again once Python runs
        if _STATE.stderr is None:
            _STATE.stderr, sys.stderr = sys.stderr, _DropCasadiInterruptWarnings(sys.stderr)
    if _should_raise(frame):
        raise Interrupted(signum)


def _on_alarm(signum, frame):
    if _STATE.signum is None:
        _disarm_timer()
    elif _should_raise(frame):
        raise Interrupted(_STATE.signum)
    elif not _STATE.anywhere and _where(frame) == "outside":
        _disarm_timer()  # the call is over: its caller checks the flag


def install(anywhere: bool = False) -> bool:
    """Our handlers for SIGINT and SIGTERM (and SIGALRM for the timer). False where signals
    cannot be handled (not the main thread): then Python's defaults stay."""
    try:
        for signum in (*STOP_SIGNALS, signal.SIGALRM):
            _STATE.previous.setdefault(signum, signal.getsignal(signum))
        for signum in STOP_SIGNALS:
            signal.signal(signum, _on_stop_signal)
        signal.signal(signal.SIGALRM, _on_alarm)
    except ValueError:  # signal only works in the main thread of the main interpreter
        _STATE.previous.clear()
        return False
    _STATE.anywhere = anywhere
    return True


def uninstall():
    """Back to the handlers found by `install`, and a fresh state (tests install more than once)."""
    _disarm_timer()
    if _STATE.stderr is not None:
        sys.stderr.flush()
        sys.stderr, _STATE.stderr = _STATE.stderr, None
    for signum, handler in _STATE.previous.items():
        signal.signal(signum, handler)
    _STATE.previous.clear()
    _STATE.signum, _STATE.anywhere = None, False


def ignore_in_worker():
    """A worker process leaves stopping to its parent: a terminal's Ctrl-C reaches the whole
    process group, and a worker that died of it (or whose solve IPOPT cut short) would turn
    into a retried or failed call instead of a stop. The parent ends its workers itself."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not this process's main thread (some Ray actors): Ray handles it there
        pass


def stop_message(exc: Interrupted, resume_hint: str | None = None) -> str:
    """The one line printed on a stop."""
    done = "" if exc.calls is None else f" after {exc.calls} oracle calls"
    name = signal.Signals(exc.signum).name
    if resume_hint:
        return f"interrupted ({name}){done}; continue with: {resume_hint}"
    saved = f" (every call is saved in {exc.directory})" if exc.directory is not None else ""
    return f"interrupted ({name}){done}{saved}"


class stop_cleanly:
    """Wrap a script's main (`with stop_cleanly(): main()`): a first SIGINT/SIGTERM stops it at
    the next safe point with one line and exit 130/143, a second at once.

    `anywhere=True` for scripts that keep nothing between oracle calls (timing benchmarks
    calling an oracle directly): the stop is raised wherever the signal lands. A class, not a
    generator: its __exit__ runs in this module, where the timer never raises."""

    def __init__(self, resume_hint: str | None = None, anywhere: bool = False):
        self.resume_hint, self.anywhere = resume_hint, anywhere

    def __enter__(self):
        install(self.anywhere)
        return self

    def __exit__(self, exc_type, exc, tb):
        stop = _STATE.signum
        _STATE.anywhere = False
        _disarm_timer()  # a second signal while the line is printed still exits at once
        try:
            if exc_type is not None and issubclass(exc_type, Interrupted):
                print(stop_message(exc, self.resume_hint), file=sys.stderr, flush=True)
                raise SystemExit(exc.exit_code) from None
            if stop is not None and exc_type is None:
                # the stop came after the last oracle call: the run finished and saved everything
                print(f"{signal.Signals(stop).name} came after the last oracle call; the run finished",
                      file=sys.stderr, flush=True)
        finally:
            uninstall()
        return False


def resume_command(script: str, run_dir) -> str:
    """`python scripts/train.py resume=DIR`, quoted for a shell."""
    return f"python {script} {shlex.quote(f'resume={run_dir}')}"
