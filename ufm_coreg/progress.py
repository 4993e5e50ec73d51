"""Progress and cancellation: a tiny protocol the caller passes in.

The CLI passes a tqdm bar or a JSON-lines reporter, QGIS wraps its ``QgsProcessingFeedback``, the API
uses :class:`NullReporter` by default. The library calls these methods and never prints.
"""
from __future__ import annotations

import json
import sys
import time
from typing import IO, Protocol, runtime_checkable

from .errors import CancelledError


@runtime_checkable
class Reporter(Protocol):
    def progress(self, fraction: float, message: str | None = None) -> None:
        """Overall progress in [0, 1]."""

    def info(self, message: str) -> None: ...

    def warning(self, message: str) -> None: ...

    def is_cancelled(self) -> bool: ...


class NullReporter:
    """Reports nothing and is never cancelled."""

    def progress(self, fraction: float, message: str | None = None) -> None:
        pass

    def info(self, message: str) -> None:
        pass

    def warning(self, message: str) -> None:
        pass

    def is_cancelled(self) -> bool:
        return False


class JsonLinesReporter:
    """Machine-readable progress, one JSON object per line (used by ``--progress json`` and QGIS).

    Lines look like ``{"event": "progress", "progress": 42.0, "message": "matching tiles"}``,
    ``{"event": "info", "message": "..."}`` or ``{"event": "warning", "message": "..."}``; ``progress``
    is a percentage in [0, 100] and never decreases.
    """

    def __init__(self, stream: IO[str] | None = None):
        self.stream = stream or sys.stderr
        self._last = 0.0

    def _emit(self, obj: dict) -> None:
        obj["time"] = round(time.time(), 3)
        self.stream.write(json.dumps(obj) + "\n")
        self.stream.flush()

    def progress(self, fraction: float, message: str | None = None) -> None:
        pct = max(self._last, min(100.0, 100.0 * float(fraction)))
        self._last = pct
        self._emit({"event": "progress", "progress": round(pct, 2), "message": message})

    def info(self, message: str) -> None:
        self._emit({"event": "info", "message": message})

    def warning(self, message: str) -> None:
        self._emit({"event": "warning", "message": message})

    def is_cancelled(self) -> bool:
        return False


class Stage:
    """Maps progress of one step onto a sub-range [start, end] of a parent reporter."""

    def __init__(self, parent: Reporter, start: float, end: float):
        self.parent, self.start, self.end = parent, start, end

    def progress(self, fraction: float, message: str | None = None) -> None:
        f = min(1.0, max(0.0, fraction))
        self.parent.progress(self.start + (self.end - self.start) * f, message)

    def info(self, message: str) -> None:
        self.parent.info(message)

    def warning(self, message: str) -> None:
        self.parent.warning(message)

    def is_cancelled(self) -> bool:
        return self.parent.is_cancelled()


def check_cancelled(reporter: Reporter) -> None:
    """Raise :class:`CancelledError` if the reporter says the user cancelled."""
    if reporter.is_cancelled():
        raise CancelledError("cancelled by the user; no output was written")
