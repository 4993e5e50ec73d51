"""A Dask distributed tile executor: the engine's tile tasks on a Dask cluster.

Three ways to get one::

    DaskExecutor(client)                       # wrap a dask.distributed.Client you own (not closed here)
    DaskExecutor(scheduler="tcp://host:8786")  # connect to a running scheduler (closed by close())
    DaskExecutor(n_workers=2)                  # start a LocalCluster: processes, 1 thread per worker

``ufm_coreg.coregister(..., executor=client)`` accepts a bare ``Client`` too (see
:func:`coerce_executor`). Tile tasks (:class:`~ufm_coreg.execute.tasks.TileTask`) carry raster
*paths* and windows (work-grid masks travel inside the task, as compressed bits): every worker opens
the rasters itself (so it needs read access to the same paths, e.g. a shared file system or URLs
GDAL reads such as ``/vsis3/...``), builds its matcher once per process (the per-process cache of
:mod:`ufm_coreg.execute.tasks`, keyed by the matcher spec) and returns only matches. The fit and the write happen once, in the calling process.

Worker processes run one task at a time: a process-wide lock guards the per-process matcher and
raster caches, so a worker started with several threads is still correct (just not faster; start
workers with ``--nthreads 1`` and more processes instead). OpenCV in a worker uses as many threads as
the worker has (Dask sets ``OMP_NUM_THREADS=1`` for numpy and torch; OpenCV needs telling).

Dask's nanny also starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which turns off glibc's
adaptive mmap threshold: every array above 128 KB is then a fresh ``mmap`` that the kernel zero-fills
page by page. The matchers allocate many such arrays per tile (FFTs, feature stacks), and one UFM tile
ran 2.75× slower that way (0.97 → 2.67 s, 26× the page faults; ``docs/dask.md``). Before its first
task each worker process therefore restores the adaptive limits' upper values with ``mallopt``
(:func:`tune_malloc`: mmap threshold 32 MB, trim threshold 64 MB, glibc only); a worker keeps up to
64 MB of freed heap instead of returning it at once. ``DaskExecutor(tune_malloc=False)`` leaves the
workers' allocator as Dask set it.

``dask[distributed]`` is an optional extra (``pip install 'ufm-coreg[distributed]'``); it is imported
only when a Dask executor is made.
"""
from __future__ import annotations

import logging
import threading
from typing import Any, Callable, Iterator, Sequence

from ..errors import ConfigError, CoregistrationError
from ..matching.base import available_cores

log = logging.getLogger(__name__)

__all__ = ["DaskExecutor", "coerce_executor", "is_dask_client", "worker_environment", "require_distributed",
           "tune_malloc"]

#: how long to wait for the first worker of a cluster we connect to
WAIT_FOR_WORKERS_S = 60.0
#: how long to try to reach a scheduler
CONNECT_TIMEOUT_S = 10.0

_TASK_LOCK = threading.Lock()


def require_distributed():
    """The ``distributed`` module, or a :class:`~ufm_coreg.errors.ConfigError` saying how to install it."""
    try:
        import distributed
    except ImportError as exc:
        raise ConfigError(
            "the Dask executor needs dask[distributed], which is not installed; "
            "install it with: pip install 'ufm-coreg[distributed]' (or drop --dask-scheduler/--executor dask)"
        ) from exc
    return distributed


def is_dask_client(obj) -> bool:
    """True for a ``distributed.Client`` (checked without importing distributed)."""
    mod = type(obj).__module__ or ""
    return mod.split(".")[0] == "distributed" and type(obj).__name__ == "Client"


def coerce_executor(executor):
    """``None`` -> ``None``; a ``distributed.Client`` -> a :class:`DaskExecutor` wrapping it (the
    client is not closed by it); an executor (``map`` + ``close``) as it is; anything else raises."""
    if executor is None:
        return None
    if is_dask_client(executor):
        return DaskExecutor(executor)
    if callable(getattr(executor, "map", None)) and callable(getattr(executor, "close", None)):
        return executor
    raise ConfigError(
        f"executor must be an executor (map + close), a dask.distributed.Client or None, got "
        f"{type(executor).__name__}; see ufm_coreg.execute"
    )


def worker_environment() -> dict:
    """What a worker runs (checked against the client's): package versions and the process id."""
    import os

    import numpy
    import rasterio

    import ufm_coreg

    return {"ufm_coreg": ufm_coreg.__version__, "rasterio": rasterio.__version__,
            "gdal": rasterio.__gdal_version__, "numpy": numpy.__version__, "pid": os.getpid()}


def _worker_has_cuda() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def _close_readers() -> int:
    from .tasks import close_cached_readers

    close_cached_readers()
    return 0


_THREADS_SET = False
_MALLOC_TUNED = False

#: glibc's mallopt parameters and the values :func:`tune_malloc` sets (the ceilings of glibc's own
#: adaptive thresholds on 64-bit systems)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES, TRIM_THRESHOLD_BYTES = 32 * 1024 * 1024, 64 * 1024 * 1024


def tune_malloc() -> bool:
    """Once per process: raise glibc's mmap threshold to 32 MB and its trim threshold to 64 MB, so
    that arrays of a few MB are reused from the heap instead of being mapped and zero-filled anew each
    time (what ``MALLOC_TRIM_THRESHOLD_``, set by Dask's nanny, causes). True when applied (or already),
    False where there is no glibc."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return True
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError) as exc:  # not glibc (macOS, Windows, musl without mallopt)
        log.debug("no glibc mallopt here: %s", exc)
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    _MALLOC_TUNED = bool(ok)
    return _MALLOC_TUNED


def _limit_threads() -> None:
    """Once per worker process: OpenCV uses as many threads as the worker has (Dask already sets
    ``OMP_NUM_THREADS``, which numpy and torch follow, but OpenCV ignores it), so that N worker
    processes on N cores do not each start N threads."""
    global _THREADS_SET
    if _THREADS_SET:
        return
    _THREADS_SET = True
    try:
        from distributed import get_worker

        n = int(get_worker().state.nthreads)
        import cv2

        cv2.setNumThreads(max(1, n))
    except Exception as exc:  # pragma: no cover - not on a worker, or no OpenCV
        log.debug("could not limit the worker's threads: %s", exc)


def _run_locked(task, fn: Callable[[Any], Any], malloc: bool = True):
    """Run ``fn(task)`` on a worker, one task per process at a time (see the module docstring);
    ``malloc``: apply :func:`tune_malloc` first.

    A raster the worker cannot open becomes an :class:`~ufm_coreg.errors.InputError` here, on the
    worker (GDAL's exceptions do not always survive the trip back to the client)."""
    from ..errors import UfmError

    with _TASK_LOCK:
        _limit_threads()
        if malloc:
            tune_malloc()
        try:
            return fn(task)
        except UfmError:
            raise
        except Exception as exc:
            from rasterio.errors import RasterioIOError

            if not isinstance(exc, (RasterioIOError, OSError)):
                raise
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    from ..errors import InputError

    # raised outside the except block: no __context__ chain to a GDAL error that may not pickle
    raise InputError(
        f"a Dask worker could not read a raster ({msg}); every worker needs read access to the same "
        "paths: use a shared file system or URLs GDAL reads (e.g. /vsis3/bucket/scene.tif)"
    )


class DaskExecutor:
    """Runs tile tasks on a Dask cluster; ``map`` yields the results in task order.

    client: a ``distributed.Client`` (yours: ``close()`` leaves it open); or scheduler: the address
    of a running scheduler (``tcp://host:8786``); or n_workers: start a ``LocalCluster`` with that
    many worker processes of ``threads_per_worker`` threads (default 1) and ``memory_limit`` each.
    check_versions: refuse workers that run another ufm-coreg version than this process.
    tune_malloc: restore glibc's allocator thresholds on the workers (:func:`tune_malloc`).
    retries: how often Dask re-runs a task whose worker died. connect_timeout_s: how long to try to
    reach ``scheduler``; wait_for_workers_s: how long to wait there for a first worker.
    """

    name = "dask"

    def __init__(self, client=None, *, scheduler: str | None = None, n_workers: int | None = None,
                 threads_per_worker: int = 1, memory_limit: str | int = "auto", check_versions: bool = True,
                 retries: int = 0, wait_for_workers_s: float = WAIT_FOR_WORKERS_S,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S, tune_malloc: bool = True, **cluster_kwargs):
        given = sum(x is not None for x in (client, scheduler, n_workers))
        if given > 1:
            raise ConfigError("give one of client, scheduler or n_workers to DaskExecutor, not several")
        self._own_client = client is None
        self._cluster = None
        self.retries = int(retries)
        self.tune_malloc = bool(tune_malloc)
        self._cuda: bool | None = None
        if client is None:
            distributed = require_distributed()
            if scheduler is not None:
                try:
                    client = distributed.Client(scheduler, timeout=connect_timeout_s)
                except (OSError, TimeoutError) as exc:
                    raise ConfigError(
                        f"could not reach the Dask scheduler at {scheduler} ({exc}); check the address "
                        "(tcp://host:port) and that 'dask scheduler' is running there"
                    ) from exc
            else:
                n = int(n_workers) if n_workers is not None else available_cores()
                if n < 1:
                    raise ConfigError(f"n_workers must be at least 1, got {n_workers}")
                cluster_kwargs.setdefault("dashboard_address", "127.0.0.1:0")  # a free port, never 8787
                cluster_kwargs.setdefault("silence_logs", logging.WARNING)
                self._cluster = distributed.LocalCluster(
                    n_workers=n, threads_per_worker=int(threads_per_worker), processes=True,
                    memory_limit=memory_limit, **cluster_kwargs)
                client = distributed.Client(self._cluster)
        self.client = client
        try:
            if scheduler is not None and wait_for_workers_s:
                self._wait_for_workers(wait_for_workers_s)
            if check_versions:
                self.check_workers()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ cluster facts
    @property
    def address(self) -> str:
        return str(getattr(self.client.scheduler, "address", "?"))

    @property
    def n_workers(self) -> int:
        """Worker processes known to the scheduler now."""
        return len(self.client.scheduler_info().get("workers", {}))

    def __repr__(self) -> str:
        return f"DaskExecutor({self.address}, workers={self.n_workers})"

    def _wait_for_workers(self, timeout: float) -> None:
        try:
            self.client.wait_for_workers(1, timeout=timeout)
        except TimeoutError as exc:
            raise ConfigError(
                f"the Dask scheduler at {self.address} has no worker after {timeout:.0f} s; start workers with "
                f"'dask worker {self.address} --nthreads 1'"
            ) from exc

    def check_workers(self) -> dict:
        """``{worker address: environment}``; raises when a worker cannot import ufm_coreg or runs
        another version than this process."""
        import ufm_coreg

        try:
            envs = self.client.run(worker_environment)
        except Exception as exc:  # a worker without ufm-coreg fails to unpickle the function
            raise ConfigError(
                f"a Dask worker of {self.address} cannot run ufm-coreg ({type(exc).__name__}: {exc}); install "
                f"ufm-coreg {ufm_coreg.__version__} (and its weights) in every worker environment"
            ) from exc
        bad = {a: e["ufm_coreg"] for a, e in envs.items() if e.get("ufm_coreg") != ufm_coreg.__version__}
        if bad:
            addr, ver = next(iter(bad.items()))
            raise ConfigError(
                f"Dask worker {addr} runs ufm-coreg {ver}, this process {ufm_coreg.__version__}; install the same "
                "ufm-coreg version on every worker"
            )
        return envs

    def has_cuda(self) -> bool:
        """Whether the workers see a CUDA GPU (asked once; imports torch on the workers)."""
        if self._cuda is None:
            try:
                self._cuda = any(self.client.run(_worker_has_cuda).values())
            except Exception as exc:  # pragma: no cover - a worker that cannot import torch
                log.debug("could not ask the Dask workers for CUDA: %s", exc)
                self._cuda = False
        return self._cuda

    # ------------------------------------------------------------------ the executor protocol
    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Any]:
        """Submit every task now, yield the results in task order.

        On an error or an interruption the tasks not yet finished are cancelled. Errors raised by
        ``fn`` on a worker are re-raised here as they are; a worker that died becomes a
        :class:`~ufm_coreg.errors.CoregistrationError`.
        """
        tasks = list(tasks)
        if not tasks:
            return
        futures = self.client.map(_run_locked, tasks, fn=fn, malloc=self.tune_malloc, pure=False, retries=self.retries,
                                  key="ufm-tile")
        try:
            for i in range(len(futures)):
                try:
                    result = futures[i].result()
                except Exception as exc:
                    if type(exc).__name__ in ("KilledWorker", "CommClosedError", "FutureCancelledError",
                                              "CancelledError"):
                        raise CoregistrationError(
                            f"a Dask worker died or the cluster went away while matching tiles ({type(exc).__name__}: "
                            f"{exc}); it may have run out of memory: give the workers more memory or use fewer "
                            "threads per worker"
                        ) from exc
                    raise
                futures[i] = None  # let the scheduler forget the result
                yield result
        finally:
            pending = [f for f in futures if f is not None and not f.done()]
            if pending:
                try:
                    self.client.cancel(pending)
                except Exception:  # pragma: no cover - best effort while unwinding
                    pass

    def release_readers(self) -> None:
        """Close the rasters every worker keeps open between tasks (end of a run)."""
        try:
            self.client.run(_close_readers)
        except Exception as exc:  # pragma: no cover - best effort
            log.debug("could not close the workers' rasters: %s", exc)

    def close(self) -> None:
        """Close the client and cluster this executor started (a client passed in stays open)."""
        if self._own_client and self.client is not None:
            try:
                self.client.close()
            except Exception:  # pragma: no cover
                pass
            self.client = None
        if self._cluster is not None:
            try:
                self._cluster.close()
            except Exception:  # pragma: no cover
                pass
            self._cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
