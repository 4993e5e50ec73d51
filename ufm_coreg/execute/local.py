"""A local process pool executor (``concurrent.futures``), for several CPU cores.

Worker processes are started with the ``spawn`` method (safe with GDAL and torch threads), keep
their matcher and open rasters between tasks, and bound GDAL's block cache. Results come back in
task order. On an error or ``KeyboardInterrupt`` pending tasks are cancelled and the pool is shut
down.
"""
from __future__ import annotations

import logging
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Iterator, Sequence

log = logging.getLogger(__name__)

__all__ = ["LocalPoolExecutor"]


def _init_worker(gdal_cache_mb: int) -> None:
    from ..geo.raster import gdal_env

    env = gdal_env(gdal_cache_mb)
    env.__enter__()  # held for the life of the worker process


class LocalPoolExecutor:
    """Runs tasks in ``max_workers`` processes (default: the CPU count, at most 8)."""

    name = "local-pool"

    def __init__(self, max_workers: int | None = None, gdal_cache_mb: int = 64, start_method: str = "spawn"):
        import os

        self.max_workers = int(max_workers or min(8, os.cpu_count() or 1))
        self.gdal_cache_mb = gdal_cache_mb
        self.start_method = start_method
        self._pool: ProcessPoolExecutor | None = None

    def _ensure(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.max_workers,
                mp_context=multiprocessing.get_context(self.start_method),
                initializer=_init_worker,
                initargs=(self.gdal_cache_mb,),
            )
        return self._pool

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Any]:
        from concurrent.futures.process import BrokenProcessPool

        from ..errors import CoregistrationError

        pool = self._ensure()
        futures = [pool.submit(fn, t) for t in tasks]
        try:
            for f in futures:
                yield f.result()
        except BrokenProcessPool as exc:
            self.close()
            raise CoregistrationError(
                f"a worker process died ({exc}); it may have run out of memory: use fewer --workers"
            ) from exc
        except BaseException:
            for f in futures:
                f.cancel()
            raise

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):  # pragma: no cover - best effort
        try:
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
        except Exception:
            pass
