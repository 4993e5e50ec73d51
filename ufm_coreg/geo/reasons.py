"""Verdict reasons and warnings as codes with data.

A :class:`Reason` is the engine's one-line message (it *is* that string, so reports, logs and the CLI
print it as they print any text) carrying a stable ``code`` and the numbers behind it (``data``).
Control flow and tests test codes, never wording; front ends (the QGIS plugin) may render their own
wording from the code and data and fall back to the message for a code they do not know.
``report["verdict"]`` lists the messages under ``reasons`` / ``warnings`` and the codes with their data
under ``reason_codes`` / ``warning_codes`` (same order, one object ``{"code": ..., **data}`` each).
The catalogue of codes is :data:`CODES`.
"""
from __future__ import annotations

from typing import Any

__all__ = ["Reason", "CODES", "codes_of", "reason"]

#: every code a verdict reason or warning can carry, with what it means
CODES: dict[str, str] = {
    "other": "a message without a code of its own",
}


class Reason(str):
    """A message with a ``code`` (a key of :data:`CODES`) and ``data`` (JSON-serialisable numbers)."""

    code: str
    data: dict

    def __new__(cls, code: str, message: str, **data: Any) -> "Reason":
        if code not in CODES:
            raise KeyError(f"unknown verdict reason code {code!r}; add it to ufm_coreg.geo.reasons.CODES")
        obj = super().__new__(cls, message)
        obj.code, obj.data = code, dict(data)
        return obj

    def __reduce__(self):  # pickling (process pools) keeps code and data
        return (_rebuild, (self.code, str(self), self.data))

    def to_dict(self) -> dict:
        return {"code": self.code, **self.data}


def _rebuild(code: str, message: str, data: dict) -> Reason:
    return Reason(code, message, **data)


def reason(code: str, message: str, **data: Any) -> Reason:
    """Shorthand for ``Reason(code, message, **data)``."""
    return Reason(code, message, **data)


def codes_of(messages) -> list[dict]:
    """``[{"code": ..., **data}]`` for a list of messages; a plain string gets the code ``other``."""
    return [m.to_dict() if isinstance(m, Reason) else {"code": "other"} for m in messages]
