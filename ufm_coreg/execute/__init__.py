"""Tile executors: in-process (default), a local process pool, Dask distributed (:mod:`.dask`).

See :mod:`ufm_coreg.execute.base` for the protocol and :mod:`ufm_coreg.execute.tasks` for the tile
task every executor runs.
"""
from __future__ import annotations

__all__ = ["Executor", "InProcessExecutor", "LocalPoolExecutor", "DaskExecutor", "make_executor", "EXECUTORS"]

#: executor kinds a front end may ask for (``auto``: in-process for one worker, a local pool for more)
EXECUTORS = ("auto", "in-process", "pool", "dask")


def __getattr__(name):
    if name in ("Executor", "InProcessExecutor"):
        from . import base

        return getattr(base, name)
    if name == "LocalPoolExecutor":
        from .local import LocalPoolExecutor

        return LocalPoolExecutor
    if name == "DaskExecutor":
        from .dask import DaskExecutor

        return DaskExecutor
    raise AttributeError(name)


def make_executor(workers: int = 1, gdal_cache_mb: int = 64, kind: str = "auto", scheduler: str | None = None):
    """An executor for a front end's options.

    kind ``auto``: in-process for ``workers <= 1``, a local pool otherwise (a ``scheduler`` address
    means ``dask``); ``in-process``; ``pool`` (``workers`` processes); ``dask``: connect to
    ``scheduler`` (``tcp://host:port``) or, without one, start a local Dask cluster of ``workers``
    processes with one thread each.
    """
    from ..errors import ConfigError

    if kind not in EXECUTORS:
        raise ConfigError(f"unknown executor {kind!r}; use one of {', '.join(EXECUTORS)}")
    if scheduler and kind not in ("auto", "dask"):
        raise ConfigError(f"a Dask scheduler address needs the dask executor, not {kind!r}; drop --executor {kind}")
    if kind == "dask" or scheduler:
        from .dask import DaskExecutor

        if scheduler:
            return DaskExecutor(scheduler=scheduler)
        return DaskExecutor(n_workers=max(1, int(workers or 1)))
    if kind == "pool" or (kind == "auto" and workers and workers > 1):
        from .local import LocalPoolExecutor

        return LocalPoolExecutor(max(1, int(workers or 1)), gdal_cache_mb=gdal_cache_mb)
    from .base import InProcessExecutor

    return InProcessExecutor()
