"""An airplane oracle whose calls each spend a while inside IPOPT first, for signal tests.

`oracle._target_=stall_oracle.StallingOracle` (with tests/ on PYTHONPATH) and the environment
variable TOIL_TEST_STALL_S=seconds: before every real solve, an IPOPT solve of a problem that
never converges, ended by IPOPT's own `max_wall_time`. A Ctrl-C during a call therefore lands
inside IPOPT, where CasADi catches it, as it would in a long robust solve. If that stall solve
is cut short (any status but the time limit), the call returns an `OracleFailure`, just as the
real oracle reports a solve that IPOPT ended early: so a test sees an interrupted call that
was recorded as "no plan found". TOIL_TEST_STALL_FROM=k: each oracle object (one per process)
answers its first k calls without stalling, so a test can wait for saved calls before it
signals. With TOIL_TEST_STALL_S unset or 0 the oracle is the real one, answer for answer (a
resumed run compares equal to an uninterrupted one).
"""

import os

import casadi as ca

from domains.airplane.oracle import AirplaneOracle
from toil.types import OracleFailure


def _stall_solver(seconds: float):
    x = ca.MX.sym("x", 200)
    g = ca.vertcat(*[ca.sin(x[i]) * x[i + 1] - 0.3 for i in range(199)])
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.max_iter": 10 ** 8,
            "ipopt.tol": 1e-300, "ipopt.acceptable_iter": 0, "ipopt.max_wall_time": seconds}
    return ca.nlpsol("stall", "ipopt", {"x": x, "f": ca.sumsqr(x - 1), "g": g}, opts)


class StallingOracle(AirplaneOracle):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.stall_s = float(os.environ.get("TOIL_TEST_STALL_S", "0") or 0)
        self.stall_from = int(os.environ.get("TOIL_TEST_STALL_FROM", "0") or 0)
        self._stall = _stall_solver(self.stall_s) if self.stall_s > 0 else None
        self.n_calls = 0

    def solve(self, x0, task, rng=None):
        self.n_calls += 1
        if self._stall is not None and self.n_calls > self.stall_from:
            self._stall(x0=0.05, lbg=0, ubg=0)
            status = self._stall.stats()["return_status"]
            if status != "Maximum_WallTime_Exceeded":
                return OracleFailure(reason=f"stall solve ended early: {status}")
        return super().solve(x0, task, rng)
