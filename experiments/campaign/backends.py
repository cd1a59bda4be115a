"""Where a campaign's trials run: the executors behind ``exolift campaign --backend``.

A backend only has to run ``fn(*args)`` somewhere and hand back a
:class:`concurrent.futures.Future`; everything else (the plan, the trial folders, resume,
``campaign.json``, the results) is shared by :mod:`experiments.campaign`. Backends:

* :class:`LocalBackend` (``--backend local``): ``W`` worker processes (one single-process
  :class:`~concurrent.futures.ProcessPoolExecutor` each, so that the campaign can send a
  subject's trials to the worker that already holds its calibration) started with the *spawn*
  method (forking after a GL context hangs, and spawn gives every trial a fresh interpreter
  state on any platform). Each worker runs one BLAS / OpenMP / torch / llvmpipe thread
  (:data:`WORKER_THREAD_VARS`): W workers on W cores then do not oversubscribe them, and a
  trial's numbers do not depend on how many workers ran beside it. Workers exit when their
  driver dies (:func:`watch_parent`) and are terminated when it stops on an error.
* :class:`RayBackend` (``--backend ray``, the ``ray`` extra): the same function submitted as a
  Ray remote task (``num_cpus=1``) on a local Ray instance (bound to the loopback address, no
  dashboard) or a cluster (``--ray-address`` or ``RAY_ADDRESS``). Ray is imported only here,
  only when asked for.
* :class:`InProcessBackend`: runs each call at once in this process (tests, debugging).

``ships_files``: whether a worker should return its trial folder's files to the driver instead
of writing them itself. Local workers share the driver's disk and write the folder directly;
Ray workers may be on other machines, so they return the files' bytes and the driver writes
the folder (atomically, in the same layout), which makes a shared file system unnecessary.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

from exolift.errors import ExoliftError

BACKENDS = ("local", "ray")


class BackendError(ExoliftError):
    """A backend that cannot start (missing dependency, bad worker count, unreachable cluster)."""


class Backend:
    """An executor of independent calls; use as a context manager.

    ``slots``: whether :meth:`submit` honours ``slot=`` (a call sent to one particular worker,
    ``0 <= slot < workers``, which then runs nothing else at the same time); backends without
    slots ignore it.
    """

    name = "abstract"
    ships_files = False
    workers = 1
    slots = False

    def submit(
        self, fn: Callable, *args: Any, slot: int | None = None
    ) -> cf.Future:  # pragma: no cover - interface
        raise NotImplementedError

    def shutdown(self, cancel: bool = False) -> None:
        return None

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.shutdown(cancel=exc_type is not None)


class InProcessBackend(Backend):
    """Runs each submitted call immediately in the calling process (no parallelism)."""

    name = "inprocess"

    def __init__(self, workers: int = 1, *, ships_files: bool = False) -> None:
        self.workers = max(1, int(workers))
        self.ships_files = ships_files

    def submit(self, fn, *args, slot: int | None = None) -> cf.Future:
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            fut.set_exception(exc)
        return fut


def watch_parent(
    ppid: int,
    *,
    interval_s: float = 1.0,
    exit_fn: Callable[[int], object] = os._exit,
    getppid: Callable[[], int] = os.getppid,
) -> None:
    """Return (after ``exit_fn(1)``) once this process's parent is no longer ``ppid``.

    A worker's parent is the campaign's driver; when it dies (killed, crashed) the worker is
    re-parented and ``getppid()`` changes, so the worker exits instead of running on alone.
    """
    while getppid() == ppid:
        time.sleep(interval_s)
    exit_fn(1)


_IN_TASK = False


def _terminate_worker(signum, frame):
    if not _IN_TASK:  # idle: nothing to clean up
        os._exit(128 + signum)
    from exolift.io import terminated

    raise terminated(signum)


def _call_in_worker(fn: Callable, *args: Any):
    """Run ``fn(*args)`` in a local worker, marked busy (SIGTERM then cleans up and raises)."""
    global _IN_TASK
    _IN_TASK = True
    try:
        return fn(*args)
    finally:
        _IN_TASK = False


#: Environment variables that set a worker's thread pools to one thread: OpenMP (torch's
#: intra-op pool reads it when torch is first imported), the BLAS libraries, and Mesa's
#: llvmpipe software rasteriser (its render threads, when EGL has no GPU).
WORKER_THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "LP_NUM_THREADS",
)


def pin_threads(n: int = 1) -> None:
    """Run this process's thread pools with ``n`` threads: the environment for libraries not
    loaded yet (torch, the GL driver), ``threadpoolctl`` for the BLAS already loaded, and torch
    itself if it is."""
    import sys

    for var in WORKER_THREAD_VARS:
        os.environ[var] = str(n)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        pass
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)


def worker_init(ppid: int, interval_s: float = 1.0) -> None:
    """Initializer of a local worker: one thread per pool (:func:`pin_threads`); exit when the
    driver ``ppid`` dies (a daemon thread running :func:`watch_parent`); SIGTERM / SIGINT
    during a trial raise, so a trial folder being written is removed, and end an idle worker
    at once."""
    pin_threads(1)
    threading.Thread(
        target=watch_parent,
        args=(ppid,),
        kwargs={"interval_s": interval_s},
        name="exolift-parent-watch",
        daemon=True,
    ).start()
    for sig in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C reaches the workers too
        signal.signal(sig, _terminate_worker)


class LocalBackend(Backend):
    """``workers`` spawned worker processes on this machine; they exit if the driver dies.

    ``submit(..., slot=i)`` runs the call on worker ``i`` (one call at a time per worker);
    without a slot, on the first idle worker (or the least loaded one)."""

    name = "local"
    slots = True

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise BackendError(f"--workers must be at least 1, got {workers}")
        self.workers = int(workers)
        ctx = multiprocessing.get_context("spawn")
        self._pools = [
            cf.ProcessPoolExecutor(
                max_workers=1, mp_context=ctx, initializer=worker_init, initargs=(os.getpid(),)
            )
            for _ in range(self.workers)
        ]
        self._load = [0] * self.workers

    def submit(self, fn, *args, slot: int | None = None) -> cf.Future:
        if slot is None:
            slot = min(range(self.workers), key=self._load.__getitem__)
        elif not 0 <= slot < self.workers:
            raise BackendError(f"slot {slot} is not a worker of {self.workers}")
        self._load[slot] += 1
        fut = self._pools[slot].submit(_call_in_worker, fn, *args)
        fut.add_done_callback(lambda _f, s=slot: self._done(s))
        return fut

    def _done(self, slot: int) -> None:
        self._load[slot] -= 1

    def shutdown(self, cancel: bool = False) -> None:
        if cancel:  # an error or a signal in the driver: stop the running trials too
            procs = [
                p
                for pool in self._pools
                for p in list((getattr(pool, "_processes", None) or {}).values())
            ]
            for pool in self._pools:
                pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=10)
                if p.is_alive():
                    p.kill()
        for pool in self._pools:
            pool.shutdown(wait=True, cancel_futures=cancel)


def import_ray():
    """``ray``, or a one-line :class:`BackendError` saying how to install it."""
    try:
        import ray  # noqa: PLC0415 - optional dependency, imported only when asked for
    except ImportError as exc:
        raise BackendError(
            "the ray backend needs the optional dependency ray; "
            "install it with: pip install exolift[ray]"
        ) from exc
    return ray


#: What a local Ray instance that exolift starts is told: listen on the loopback address
#: only (``_node_ip_address``), no dashboard (docs/campaigns.md).
LOCAL_RAY_INIT = {
    "_node_ip_address": "127.0.0.1",
    "include_dashboard": False,
    "dashboard_host": "127.0.0.1",
}


class RayBackend(Backend):
    """Ray remote tasks, one CPU each, on ``address`` (``RAY_ADDRESS``; default: local Ray).

    ``workers`` caps the trials in flight at once (default: the cluster's CPU count).
    """

    name = "ray"
    ships_files = True

    def __init__(
        self,
        workers: int | None = None,
        *,
        address: str | None = None,
        runtime_env: dict | None = None,
    ) -> None:
        ray = import_ray()
        self._ray = ray
        address = address or os.environ.get("RAY_ADDRESS") or None
        self._own = not ray.is_initialized()
        if self._own:
            kw: dict = {"ignore_reinit_error": True, "log_to_driver": False}
            if address:
                kw["address"] = address
            else:  # a local instance: on the loopback address only, no dashboard
                kw.update(LOCAL_RAY_INIT)
                if workers:
                    kw["num_cpus"] = int(workers)
            if runtime_env:
                kw["runtime_env"] = runtime_env
            try:
                ray.init(**kw)
            except Exception as exc:  # noqa: BLE001 - ray raises many kinds here
                where = address or "a local instance"
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise BackendError(f"could not start or reach Ray at {where}: {msg}") from exc
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = int(workers) if workers else max(1, cpus)
        self._remote: dict[Callable, Any] = {}

    def submit(self, fn, *args, slot: int | None = None) -> cf.Future:
        rf = self._remote.get(fn)
        if rf is None:
            rf = self._ray.remote(num_cpus=1, max_retries=0)(fn)
            self._remote[fn] = rf
        return rf.remote(*args).future()

    def shutdown(self, cancel: bool = False) -> None:
        if self._own and self._ray.is_initialized():
            self._ray.shutdown()


def make_backend(
    name: str, workers: int | None = None, *, ray_address: str | None = None
) -> Backend:
    """The backend called ``name`` (``local`` or ``ray``)."""
    if name == "local":
        return LocalBackend(workers if workers is not None else (os.cpu_count() or 1))
    if name == "ray":
        if workers is not None and workers < 1:
            raise BackendError(f"--workers must be at least 1, got {workers}")
        return RayBackend(workers, address=ray_address)
    raise BackendError(f"unknown backend {name!r}; use one of {', '.join(BACKENDS)}")
