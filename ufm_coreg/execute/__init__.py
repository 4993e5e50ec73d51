"""Tile executors: in-process (default), local process pool; a Dask executor plugs in later.

See :mod:`ufm_coreg.execute.base` for the protocol and :mod:`ufm_coreg.execute.tasks` for the tile
task every executor runs.
"""
from __future__ import annotations

__all__ = ["Executor", "InProcessExecutor", "LocalPoolExecutor", "make_executor"]


def __getattr__(name):
    if name in ("Executor", "InProcessExecutor"):
        from . import base

        return getattr(base, name)
    if name == "LocalPoolExecutor":
        from .local import LocalPoolExecutor

        return LocalPoolExecutor
    raise AttributeError(name)


def make_executor(workers: int = 1, gdal_cache_mb: int = 64):
    """The in-process executor for ``workers <= 1``, a local pool otherwise."""
    if workers and workers > 1:
        from .local import LocalPoolExecutor

        return LocalPoolExecutor(workers, gdal_cache_mb=gdal_cache_mb)
    from .base import InProcessExecutor

    return InProcessExecutor()
