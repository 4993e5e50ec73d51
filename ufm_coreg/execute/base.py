"""The executor protocol: how tile tasks are run (in this process, a local pool, later Dask).

An executor maps a picklable, module-level function over a list of small picklable tasks and yields
the results **in task order**. Tasks carry raster *paths* and window specs, never image pixels (only
their mask windows, as compressed bits): workers read their own windows and return only matches, so
what crosses a process (or network) boundary stays small. The engine hands tasks over in batches
and checks progress/cancellation between them.

A Dask executor plugs in by implementing the same two methods (``client.map`` + ``client.gather``).
"""
from __future__ import annotations

from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence, runtime_checkable

__all__ = ["Executor", "InProcessExecutor"]


@runtime_checkable
class Executor(Protocol):
    """Runs ``fn`` over ``tasks``; ``map`` yields results in the order of ``tasks``."""

    #: a short name for the report
    name: str

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Any]: ...

    def close(self) -> None: ...


class InProcessExecutor:
    """Runs every task in the calling process, one after the other (the default).

    Exceptions (including ``KeyboardInterrupt``) propagate from the task that raised them.
    """

    name = "in-process"

    def map(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        for task in tasks:
            yield fn(task)

    def close(self) -> None:
        from .tasks import close_cached_readers

        close_cached_readers()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
