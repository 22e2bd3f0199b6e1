"""CasADi/IPOPT's own warning lines go to the run's log file, not the terminal.

CasADi writes its warnings (`CasADi - ... WARNING("... NaN detected for output grad_f_x ...")`)
through Python's sys.stderr, piece by piece. An oracle that retries from another initial
guess makes them routine, and on a terminal they bury the progress lines. While a run is
inside `captured_solver_chatter()`, each such line is written to the run's log file (the
FileHandlers of the root logger: train.log under Hydra) and counted; at the end one line says
how many there were and where. Everything else on stderr passes through unchanged. Where no
log file is configured the lines are printed as before (nothing is lost).
"""

from __future__ import annotations

import logging
import sys

log = logging.getLogger("toil.solver")
_MARK = "CasADi - "


class _SolverLines:
    def __init__(self, stream, files):
        self.stream, self.files, self.pending, self.count = stream, files, "", 0

    def write(self, text: str) -> int:
        *lines, self.pending = (self.pending + text).split("\n")
        for line in lines:
            if line.startswith(_MARK):
                self.count += 1
                record = log.makeRecord(log.name, logging.INFO, __file__, 0, line, None, None)
                for handler in self.files:
                    handler.handle(record)
            else:
                self.stream.write(line + "\n")
        if self.pending and not _MARK.startswith(self.pending[:len(_MARK)]):  # not a solver line begun
            self.stream.write(self.pending)
            self.pending = ""
        return len(text)

    def flush(self):
        self.stream.flush()

    def __getattr__(self, name):
        return getattr(self.stream, name)


class captured_solver_chatter:
    """`with captured_solver_chatter(): ...`: CasADi's lines into the run's log file, counted."""

    def __enter__(self):
        files = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
        self.filter = None
        if files:
            self.previous, self.filter = sys.stderr, _SolverLines(sys.stderr, files)
            sys.stderr = self.filter
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.filter is None:
            return False
        if sys.stderr is self.filter:
            sys.stderr = self.previous
        if self.filter.pending:
            self.previous.write(self.filter.pending)
        if self.filter.count:
            path = self.filter.files[0].baseFilename
            log.info("%d CasADi/IPOPT warning lines from the oracle's solves, in %s", self.filter.count, path)
        return False
