"""Where a campaign's flights run: local worker processes (the default) or Ray remote tasks.

An executor is a context manager with ``submit(flight, flight_dir) -> concurrent.futures.Future`` whose
result is the worker's record of the flight (a dict, see ``worker.fly_flight``), ``cancel_pending()``
(drop the flights not started yet) and ``abort()`` (stop the running ones too).

- ``local``: a ``ProcessPoolExecutor`` of ``jobs`` reused workers (forkserver start with the flight code
  preloaded, so no worker imports it twice); each worker writes the flight's log straight into the
  campaign's ``flights/<id>/`` and ignores Ctrl-C, which the runner handles.
- ``ray``: each flight is one Ray remote task (``num_cpus=1``). The task flies into a temporary folder on
  whichever node runs it and returns the log files' bytes, which the driver writes into
  ``flights/<id>/``: no shared file system is needed. Ray is an optional extra
  (``pip install 'flowdrone[ray]'``), imported only here and only when asked for. With no address a local
  Ray instance is started (and stopped at the end); ``address`` joins a running cluster (``auto``,
  ``ray://HOST:10001``), whose nodes need flowdrone installed.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import signal
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

from flowdrone_app.campaign.worker import fly_flight, fly_flight_shipped
from flowdrone_app.config.loader import ConfigError

EXECUTORS = ("local", "ray")
_PRELOAD = ("flowdrone_app.campaign.worker", "flowdrone_app.app", "sim.backend", "sim.daq", "pybullet")


class FlightExecutor(Protocol):
    name: str
    workers: int

    def __enter__(self) -> FlightExecutor: ...

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None: ...

    def submit(self, flight: dict[str, Any], flight_dir: Path) -> cf.Future[dict[str, Any]]: ...

    def cancel_pending(self) -> None: ...

    def abort(self) -> None: ...


def _init_local_worker() -> None:
    """Worker start-up: leave Ctrl-C to the campaign runner; import the flight code once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import importlib

    for name in _PRELOAD:
        importlib.import_module(name)


def _start_context() -> mp.context.BaseContext:
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(_PRELOAD))
        return ctx
    return mp.get_context("spawn")


class LocalExecutor:
    """Flights in ``jobs`` local worker processes, reused from flight to flight."""

    name = "local"

    def __init__(self, jobs: int) -> None:
        self.workers = jobs
        self._pool: cf.ProcessPoolExecutor | None = None
        self._futures: list[cf.Future[dict[str, Any]]] = []

    def __enter__(self) -> LocalExecutor:
        self._pool = self._new_pool()
        return self

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(
            max_workers=self.workers, mp_context=_start_context(), initializer=_init_local_worker
        )

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def submit(self, flight: dict[str, Any], flight_dir: Path) -> cf.Future[dict[str, Any]]:
        assert self._pool is not None, "LocalExecutor used outside 'with'"
        try:
            fut = self._pool.submit(fly_flight, flight, str(flight_dir))
        except BrokenProcessPool:
            # a worker died (killed, or a crash in native code): its flights are failed already, the
            # campaign goes on in a fresh pool
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            fut = self._pool.submit(fly_flight, flight, str(flight_dir))
        self._futures.append(fut)
        return fut

    def cancel_pending(self) -> None:
        for fut in self._futures:
            fut.cancel()

    def abort(self) -> None:
        self.cancel_pending()
        if self._pool is None:
            return
        # the pool has no public way to stop a running call: end its worker processes (ours, by pid)
        for proc in list(getattr(self._pool, "_processes", {}).values()):
            if proc.is_alive():
                proc.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None


class RayExecutor:
    """Each flight a Ray remote task; the log files come back to the driver."""

    name = "ray"

    def __init__(self, jobs: int, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError(
                "--executor ray needs Ray, an optional extra: pip install 'flowdrone[ray]' "
                "(or pip install 'ray[default]')"
            ) from None
        self._ray = ray
        self.workers = jobs
        self.address = address
        self._owns_ray = False
        self._refs: list[Any] = []
        self._remote: Any = None

    def __enter__(self) -> RayExecutor:
        ray = self._ray
        if not ray.is_initialized():
            if self.address:
                ray.init(address=self.address, log_to_driver=False)
            else:
                # "local": always a fresh instance, never a cluster some earlier `ray start` left on record
                ray.init(address="local", num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
            self._owns_ray = True
        self._remote = ray.remote(num_cpus=1, max_retries=0)(fly_flight_shipped)
        cpus = int(ray.cluster_resources().get("CPU", self.workers))
        self.workers = max(1, cpus)
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._owns_ray:
            self._ray.shutdown()
            self._owns_ray = False

    def submit(self, flight: dict[str, Any], flight_dir: Path) -> cf.Future[dict[str, Any]]:
        ref = self._remote.remote(flight)
        self._refs.append(ref)
        return ref.future()

    def cancel_pending(self) -> None:
        for ref in self._refs:
            try:
                self._ray.cancel(ref, force=False)
            except Exception:  # already finished, or the cluster is going away
                pass

    def abort(self) -> None:
        for ref in self._refs:
            try:
                self._ray.cancel(ref, force=True)
            except Exception:
                pass


def make_executor(kind: str, jobs: int | None = None, address: str | None = None) -> FlightExecutor:
    """``local`` (default) or ``ray``; ``jobs`` defaults to the number of CPUs."""
    n = jobs if jobs is not None else (os.cpu_count() or 1)
    if n < 1:
        raise ConfigError(f"--jobs {n}: must be at least 1")
    if kind == "local":
        if address:
            raise ConfigError("--ray-address needs --executor ray")
        return LocalExecutor(n)
    if kind == "ray":
        return RayExecutor(n, address)
    raise ConfigError(f"--executor {kind!r}: unknown; known: {', '.join(EXECUTORS)}")
