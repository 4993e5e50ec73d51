"""The engine's public entry points: ``coregister`` (and ``apply_solution`` to re-apply a saved solution).

Front ends (CLI, QGIS, notebooks) translate their arguments into a :class:`~ufm_coreg.config.CoregConfig`
and call one function here. The run itself is the pipeline of :mod:`ufm_coreg.engine` (DESIGN.md,
"Engine"): plan -> masks -> match -> GCPs -> fit -> verdict -> write, every output written atomically
(on any error or interruption no partial output remains). Inputs are never modified.
"""
from __future__ import annotations

from .engine.plan import resolve_matcher, resolve_modality
from .engine.report import result_tags
from .engine.result import SUMMARY_PROTOCOL, CoregResult
from .engine.run import apply_solution, coregister
from .engine.state import REPORTED

__all__ = ["coregister", "apply_solution", "CoregResult", "resolve_matcher", "resolve_modality", "SUMMARY_PROTOCOL",
           "REPORTED", "result_tags"]
