"""Where oracle calls run: in this process, in a local process pool, or on a Ray cluster.

A backend only computes; the `OracleLedger` numbers, counts and saves the calls in request
order, so the same seed gives the same trajectories whichever backend solved them. Each
worker builds its own oracle once from an `OracleFactory` (plain config dicts, so it pickles
cheaply) and keeps it: an NLP is built once per worker, not once per task.

A call that raises is a failed call; a worker that dies is replaced and its calls are retried
once, then counted as failed. Nothing hangs and nothing is dropped silently.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from toil.domain import Task
from toil.types import OracleFailure

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OracleRequest:
    call_index: int  # the ledger's number for this call (fault injection keys on it)
    x0: np.ndarray
    task: Task
    n_knots: int | None = None  # None: the configured oracle; else one built with this many knots


class OracleFactory:
    """Builds (and caches) the configured oracle, optionally for another knot count."""

    def __init__(self, domain_cfg: dict, oracle_cfg: dict, fault_every: int = 0, domain=None, oracle=None):
        self.domain_cfg, self.oracle_cfg, self.fault_every = domain_cfg, oracle_cfg, int(fault_every)
        self._domain, self._cache = domain, {}
        if oracle is not None:
            self._cache[None] = oracle

    def __getstate__(self):  # workers rebuild domain and oracles themselves
        return {"domain_cfg": self.domain_cfg, "oracle_cfg": self.oracle_cfg, "fault_every": self.fault_every}

    def __setstate__(self, state):
        self.__init__(**state)

    @property
    def domain(self):
        if self._domain is None:
            from hydra.utils import instantiate

            self._domain = instantiate(self.domain_cfg, _convert_="all")
        return self._domain

    def get(self, n_knots: int | None = None):
        if n_knots not in self._cache:
            from hydra.utils import instantiate

            extra = {} if n_knots is None else {"n_knots": int(n_knots)}
            self._cache[n_knots] = instantiate(self.oracle_cfg, domain=self.domain, _convert_="all", **extra)
        return self._cache[n_knots]

    def solve(self, request: OracleRequest):
        """One call; an exception (a crashing solver, or an injected fault) becomes a failure."""
        try:
            if self.fault_every and (request.call_index + 1) % self.fault_every == 0:
                raise RuntimeError(f"injected fault on call {request.call_index}")
            return self.get(request.n_knots).solve(request.x0, request.task)
        except Exception as exc:
            return OracleFailure(reason=f"oracle raised {type(exc).__name__}: {exc}")


class SerialBackend:
    """Every call in this process, one after another (the default)."""

    name = "serial"

    def __init__(self, factory: OracleFactory):
        self.factory = factory

    def solve_iter(self, requests):
        for r in requests:
            yield self.factory.solve(r)

    def solve_many(self, requests):
        return list(self.solve_iter(requests))

    def close(self):
        pass


def ordered_with_retry(requests, submit, wait, died, restart, what: str):
    """Results in request order, each as soon as it and those before it are done (so the ledger
    saves it at once). When a worker dies (`died` raised by `wait`): `restart()`, resubmit from
    that call; a call that kills workers twice is a failure, not a hang."""
    start, retried = 0, set()
    while start < len(requests):
        pending = [submit(r) for r in requests[start:]]
        for k, handle in enumerate(pending):
            i = start + k
            try:
                result = wait(handle)
            except died:
                log.warning("a %s died; restarting and resubmitting from call %d", what, i)
                restart()
                if i in retried:
                    yield OracleFailure(reason=f"{what} died twice while solving this call")
                    start = i + 1
                else:
                    retried.add(i)
                    start = i
                break
            yield result
        else:
            return


_WORKER_FACTORY: OracleFactory | None = None


def _init_worker(factory: OracleFactory):
    global _WORKER_FACTORY
    import os

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # one core per worker: the pool is the parallelism
    _WORKER_FACTORY = factory


def _solve_in_worker(request: OracleRequest):
    return _WORKER_FACTORY.solve(request)


class ProcessBackend:
    """A local pool of worker processes (spawned: no state shared with this process)."""

    name = "processes"

    def __init__(self, factory: OracleFactory, n_workers: int | None = None):
        import os

        self.factory = factory
        self.n_workers = int(n_workers or os.cpu_count() or 1)
        self._pool = None

    def _executor(self):
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.n_workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_init_worker, initargs=(self.factory,))
        return self._pool

    def solve_iter(self, requests):
        from concurrent.futures.process import BrokenProcessPool

        return ordered_with_retry(requests, lambda r: self._executor().submit(_solve_in_worker, r),
                                  lambda fut: fut.result(), BrokenProcessPool, self._restart, "worker process")

    def _restart(self):
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    def solve_many(self, requests):
        return list(self.solve_iter(requests))

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class RayBackend:
    """Ray actors, each holding its own oracle: `address=auto` joins a running cluster."""

    name = "ray"

    def __init__(self, factory: OracleFactory, address: str | None = None, n_workers: int | None = None):
        try:
            import ray
        except ImportError:
            from toil.errors import ConfigError

            raise ConfigError("parallel", "ray", "Ray is not installed: pip install '.[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            kwargs = {"address": address} if address else {"num_cpus": n_workers}
            ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
        self.n_workers = int(n_workers or ray.cluster_resources().get("CPU", 1))

        @ray.remote(num_cpus=1)
        class OracleActor:
            def __init__(self, factory):
                _init_worker(factory)

            def solve(self, request):
                return _solve_in_worker(request)

        self._actor_class = OracleActor
        self.factory = factory
        self._actors = [OracleActor.remote(factory) for _ in range(self.n_workers)]

    def solve_iter(self, requests):
        actors = iter(range(10 ** 12))  # round-robin over the current actors
        return ordered_with_retry(requests,
                                  lambda r: self._actors[next(actors) % len(self._actors)].solve.remote(r),
                                  self.ray.get, self.ray.exceptions.RayError, self._replace_actors, "Ray worker")

    def _replace_actors(self):
        self._actors = [self._actor_class.remote(self.factory) for _ in range(self.n_workers)]

    def solve_many(self, requests):
        return list(self.solve_iter(requests))

    def close(self):
        for a in self._actors:
            self.ray.kill(a)
        self._actors = []


def make_backend(parallel_cfg, factory: OracleFactory):
    name = parallel_cfg.get("name", "serial")
    workers = parallel_cfg.get("n_workers")
    if name == "serial":
        return SerialBackend(factory)
    if name == "processes":
        return ProcessBackend(factory, workers)
    if name == "ray":
        return RayBackend(factory, parallel_cfg.get("address"), workers)
    from toil.errors import ConfigError

    raise ConfigError("parallel", name, "valid backends are serial, processes, ray")
