"""What a run returns: :class:`CoregResult`, and the version of its ``--json`` summary."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..geo.gcps import GCPSet
    from ..geo.transforms import Transform

__all__ = ["CoregResult", "SUMMARY_PROTOCOL"]

#: version of the ``--json`` summary's layout (:meth:`CoregResult.summary`); front ends that read it
#: (the QGIS plugin) check it. Raised when a key they read changes meaning or disappears.
SUMMARY_PROTOCOL = 1


@dataclass
class CoregResult:
    """What a run returns.

    status: the verdict, ``"aligned"``, ``"aligned-with-warnings"`` or ``"refused"`` (a refused run
    raises :class:`~ufm_coreg.errors.RefusedError` or ``TooFewGCPsError`` carrying this result as
    ``.result``, unless forced); transform: the fitted ``T`` (reference work px -> moving work px;
    None when nothing could be fitted); applied_transform: the ``T`` the output was written with
    (the identity when the verdict says "already aligned"; None when nothing was applied);
    gcps: the GCPs kept after every filter (work-grid pixels); report: the report dict (also written
    as JSON when a report path applies; ``report["verdict"]`` = ``{"status", "reasons", "warnings",
    "reason_codes", "warning_codes", "already_aligned", "applied", "suggestions", "suggestion_codes",
    "evidence"}``: the codes in :mod:`ufm_coreg.geo.reasons`);
    outputs: kind -> path of every file written (``raster``, ``report``, ``points``, ``gcps``,
    ``gcp_csv``, ``vrt``, ``tile_map``).
    """

    status: str
    transform: Transform | None
    gcps: GCPSet | None
    report: dict
    outputs: dict[str, str] = field(default_factory=dict)
    applied_transform: Transform | None = None

    @property
    def verdict(self) -> dict:
        return self.report.get("verdict") or {}

    @property
    def output(self) -> str | None:
        return self.outputs.get("raster")

    @property
    def report_path(self) -> str | None:
        return self.outputs.get("report")

    @property
    def accuracy(self) -> dict:
        """``report["accuracy"]``: ``rmse_px``, ``rmse_map``, ``ce90_px``, ``max_px``, ``n_gcps``,
        ``mean_shift_px`` (the fitted ``T(p) - p`` averaged over the overlap), ``map_units_per_px``
        ({} when nothing was fitted)."""
        return self.report.get("accuracy") or {}

    @property
    def residuals(self) -> np.ndarray:
        """(N, 2) residuals ``T(ref_xy) - mov_xy`` of the GCPs the fit kept, work-grid pixels (x =
        column, y = row); an empty array when nothing was fitted."""
        if self.transform is None or self.gcps is None or not len(self.gcps):
            return np.zeros((0, 2))
        return self.transform(self.gcps.ref_xy) - self.gcps.mov_xy

    def correction(self) -> dict | None:
        """The mean displacement the output gave the moving image's content, east and north
        positive: ``{"east_px", "north_px", "east_map", "north_map"}`` (work-grid pixels and map
        units), None when no fitted correction was applied (refused, "already aligned")."""
        shift = self.accuracy.get("mean_shift_px")
        grid = self.report.get("work_grid") or {}
        if self.verdict.get("applied") != "fitted" or shift is None or "transform" not in grid:
            return None
        a, b, _, d, e, _ = grid["transform"][:6]
        dc, dr = -float(shift[0]), -float(shift[1])  # T(p) - p is where the content was; it moves back
        east, north = a * dc + b * dr, d * dc + e * dr
        res = float(grid.get("res") or np.hypot(a, d))
        return {"east_px": east / res, "north_px": north / res, "east_map": east, "north_map": north}

    def summary(self) -> dict:
        """The ``--json`` summary: status, output, report, transform, n_gcps, rmse_px, shift_px, verdict,
        applied (``fitted`` | ``identity`` | ``none``: what the output received; ``transform`` and
        ``shift_px`` describe the fit), moving and reference (the input paths: the moving one is the
        raster that was changed), correction (:meth:`correction`); protocol (:data:`SUMMARY_PROTOCOL`,
        the version of this object's layout) and outputs (kind -> path of every file written: ``raster``,
        ``report``, ``tile_map``, ``points``, ``gcps``, ``gcp_csv``, ``vrt``)."""
        acc = self.accuracy
        inputs = self.report.get("inputs") or {}
        return {
            "protocol": SUMMARY_PROTOCOL,
            "outputs": dict(self.outputs),
            "status": self.status,
            "output": self.output,
            "report": self.report_path,
            "transform": self.report.get("fit", {}).get("chosen"),
            "n_gcps": int(len(self.gcps)) if self.gcps is not None else 0,
            "rmse_px": acc.get("rmse_px"),
            "shift_px": acc.get("mean_shift_px"),
            "verdict": self.report.get("verdict"),
            "applied": (self.report.get("verdict") or {}).get("applied"),
            "moving": (inputs.get("moving") or {}).get("path"),
            "reference": (inputs.get("reference") or {}).get("path"),
            "correction": self.correction(),
        }
