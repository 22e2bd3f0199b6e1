"""Where oracle calls run: in this process, in a local process pool, or on a Ray cluster.

A backend only computes; the `OracleLedger` numbers, counts and saves the calls in request
order, so the same seed gives the same trajectories whichever backend solved them. Each
worker builds its own oracle once from an `OracleFactory` (plain config dicts, so it pickles
cheaply) and keeps it: an NLP is built once per worker, not once per task.

A call that raises becomes an `OracleError` (counted apart from "no plan found", which is an
`OracleFailure`; the ledger stops a run whose first calls all raise); a worker that dies is
replaced and its calls are retried once, then recorded as an error. Nothing hangs and nothing
is dropped silently. Workers ignore
Ctrl-C (the parent stops the run, toil/interrupt.py) and are ended by `abandon()` on a stop.
The `parallel` group is checked (`check_parallel_config`) before any worker starts.
"""

from __future__ import annotations

import logging
import socket
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from toil.domain import KnotBudget, ServesDomains, Task
from toil.errors import ConfigError
from toil.types import OracleError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OracleRequest:
    call_index: int  # the ledger's number for this call (fault injection keys on it)
    x0: np.ndarray
    task: Task
    n_knots: int | None = None  # None: the configured oracle; else its variant with this many knots


class OracleFactory:
    """Builds (and caches) the configured oracle and its knot-budget variants (`KnotBudget`)."""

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
            if n_knots is None:
                from hydra.utils import instantiate

                self._cache[None] = instantiate(self.oracle_cfg, domain=self.domain, _convert_="all")
            else:
                base = self.get(None)
                if not isinstance(base, KnotBudget):
                    raise TypeError(f"{type(base).__name__} has no knot budget (KnotBudget), asked for {n_knots}")
                self._cache[n_knots] = base.with_knots(int(n_knots))
        return self._cache[n_knots]

    def solve(self, request: OracleRequest):
        """One call; an exception (a crashing solver, or an injected fault) becomes an OracleError."""
        try:
            if self.fault_every and (request.call_index + 1) % self.fault_every == 0:
                raise RuntimeError(f"injected fault on call {request.call_index}")
            return self.get(request.n_knots).solve(request.x0, request.task)
        except Exception as exc:
            return oracle_error(exc)


def oracle_error(exc: BaseException) -> OracleError:
    """The record of a call that raised: the exception's type and the first line of its message."""
    lines = str(exc).strip().splitlines()
    return OracleError(exception=type(exc).__name__, message=lines[0] if lines else "")


def oracle_class(oracle_cfg: dict):
    """The class an oracle config's `_target_` names (imported, not built)."""
    from hydra.utils import get_class

    target = oracle_cfg.get("_target_") if isinstance(oracle_cfg, dict) else None
    if not isinstance(target, str):
        raise ConfigError("oracle._target_", target, "expected the dotted name of an oracle class")
    try:
        return get_class(target)
    except Exception as exc:
        raise ConfigError("oracle._target_", target, f"cannot be imported ({type(exc).__name__})") from None


def serves(oracle_cls, domain) -> bool:
    """Whether an oracle class declares that it serves `domain` (`ServesDomains`); an oracle
    that declares nothing is taken to serve any domain."""
    return not isinstance(oracle_cls, ServesDomains) or isinstance(domain, oracle_cls.domain_type)


def check_oracle_serves(oracle_name: str, oracle_cfg: dict, domain, conf_dir) -> None:
    """A ConfigError, before the oracle is built or called, when the configured oracle does not
    serve this domain; it names the oracle configs (conf/oracle/*.yaml) that do."""
    if serves(oracle_class(oracle_cfg), domain):
        return
    from pathlib import Path

    from omegaconf import OmegaConf

    valid = []
    for path in sorted(Path(conf_dir, "oracle").glob("*.yaml")):
        target = OmegaConf.select(_composed(path), "_target_", default=None)
        try:
            ok = isinstance(target, str) and serves(oracle_class({"_target_": target}), domain)
        except ConfigError:
            ok = False
        if ok:
            valid.append(path.stem)
    raise ConfigError("oracle", oracle_name, f"does not serve domain {domain.name}; valid oracles for it: "
                                             f"{', '.join(valid) or 'none'}")


def _composed(path):
    """An oracle config file with the `defaults` it names in its own folder folded in (enough
    to read its `_target_`)."""
    from omegaconf import OmegaConf

    node = OmegaConf.load(path)
    merged = OmegaConf.create({})
    for entry in node.get("defaults", []) or []:
        if isinstance(entry, str) and entry != "_self_" and (path.parent / f"{entry}.yaml").is_file():
            merged = OmegaConf.merge(merged, _composed(path.parent / f"{entry}.yaml"))
    body = OmegaConf.masked_copy(node, [k for k in node if k != "defaults"]) if "defaults" in node else node
    return OmegaConf.merge(merged, body)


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

    def abandon(self):
        pass  # a call in flight here was cut short by the stop itself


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
                    yield OracleError(exception="WorkerDied", message=f"a {what} died twice while solving this call")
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

    from toil.interrupt import ignore_in_worker

    ignore_in_worker()  # a terminal's Ctrl-C reaches every worker too: the parent decides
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

    def abandon(self):
        """After a stop: end the workers and their solves in flight now (waiting for them could
        take a whole oracle call, and none of their answers would be recorded)."""
        if self._pool is None:
            return
        for process in list((getattr(self._pool, "_processes", None) or {}).values()):
            process.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None


class RayBackend:
    """Ray actors, each holding its own oracle: `address=auto` joins a running cluster."""

    name = "ray"

    def __init__(self, factory: OracleFactory, address: str | None = None, n_workers: int | None = None):
        try:
            import ray
        except ImportError:
            raise ConfigError("parallel", "ray", "Ray is not installed: pip install '.[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            kwargs = {"address": address} if address else {"num_cpus": n_workers}
            try:
                ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
            except Exception as exc:  # Ray's own reason (no cluster at `auto`, refused...), one line
                where = "parallel.address" if address else "parallel"
                raise ConfigError(where, address or "ray", f"Ray did not start: {' '.join(str(exc).split())[:300]}") \
                    from None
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

    def abandon(self):
        self.close()  # killing the actors does not wait for their solves


BACKENDS = ("serial", "processes", "ray")
REACH_TIMEOUT_S = 3.0  # how long a Ray address may take to answer before it is called unreachable


def check_workers(value):
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ConfigError("parallel.n_workers", value, "expected an integer >= 1, or null for all cores")


def ray_host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a Ray address to probe, or None for `auto`/`local` (Ray finds those)."""
    if address in ("auto", "local"):
        return None
    parts = urlsplit(address if "://" in address else f"ray://{address}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ConfigError("parallel.address", address, "expected null (a local Ray), auto, host:port or "
                                                       "ray://host:port")
    return parts.hostname, port


# HTTP/2's client preface and an empty SETTINGS frame: any HTTP/2 server answers with a frame of
# its own, SETTINGS (type 4) first. Ray's GCS and Ray Client servers are gRPC, i.e. HTTP/2.
_HTTP2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def _answers_http2(sock: socket.socket, timeout_s: float) -> bool:
    sock.settimeout(timeout_s)
    header = b""
    try:
        sock.sendall(_HTTP2_HELLO)
        while len(header) < 9:
            chunk = sock.recv(9 - len(header))
            if not chunk:
                break
            header += chunk
    except (TimeoutError, ConnectionError):  # connected, but no HTTP/2 reply: not a Ray server
        return False
    return len(header) == 9 and header[3] == 4


def check_reachable(address: str, timeout_s: float = REACH_TIMEOUT_S):
    """A gRPC server must answer at the address within `timeout_s`: a TCP connection alone is not
    enough, since `ray.init` at a port where something else listens hangs without a word (tried:
    a plain HTTP server), and at one where nothing does it retries for long before a traceback."""
    target = ray_host_port(address)
    if target is None:
        return
    where = f"{target[0]}:{target[1]}"
    try:
        with socket.create_connection(target, timeout=timeout_s) as sock:
            grpc = _answers_http2(sock, timeout_s)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError("parallel.address", address,
                          f"cannot reach {where} within {timeout_s:g} s ({reason}); start the "
                          "cluster there, or use parallel.address=null for a local Ray") from None
    if not grpc:
        raise ConfigError("parallel.address", address,
                          f"something answers at {where} but not a Ray cluster (no gRPC reply within "
                          f"{timeout_s:g} s); check the port, or use parallel.address=null for a local Ray")


def check_parallel_config(parallel_cfg):
    """The `parallel` group, before any worker or cluster starts: a known backend, a worker
    count that is an integer >= 1 (or null: all cores), a Ray address that answers."""
    name = parallel_cfg.get("name", "serial")
    if name not in BACKENDS:
        raise ConfigError("parallel", name, f"valid backends are {', '.join(BACKENDS)}")
    check_workers(parallel_cfg.get("n_workers"))
    address = parallel_cfg.get("address")
    if name == "ray" and address is not None:
        if not isinstance(address, str) or not address:
            raise ConfigError("parallel.address", address, "expected null (a local Ray), auto, host:port or "
                                                           "ray://host:port")
        check_reachable(address)


def make_backend(parallel_cfg, factory: OracleFactory):
    check_parallel_config(parallel_cfg)
    name = parallel_cfg.get("name", "serial")
    workers = parallel_cfg.get("n_workers")
    if name == "serial":
        return SerialBackend(factory)
    if name == "processes":
        return ProcessBackend(factory, workers)
    return RayBackend(factory, parallel_cfg.get("address"), workers)
