"""The JSON report of a run and the re-appliable *solution* it carries.

Top-level keys of a report (``format`` = ``"ufm-coreg-report"``, ``version`` = 1): ``status``,
``inputs``, ``modalities``, ``work_grid``, ``matcher``, ``tiles`` (one entry per tile: window,
n_matches, n_kept, status), ``gcps`` (counts before/after every filter stage), ``fit`` (chosen
model, CV table, reason), ``accuracy`` (residual RMSE in px and map units, CE90, max, mean shift),
``timings`` (seconds per phase), ``outputs``, ``masks`` (what each side's masks removed, or None),
``verdict``, ``config`` and ``solution`` (None when the run was refused).

``verdict`` (:class:`ufm_coreg.geo.quality.Verdict`, docs/trust.md) = ``{"status": "aligned" |
"aligned-with-warnings" | "refused", "reasons": [...], "warnings": [...], "already_aligned": bool,
"applied": "fitted" | "identity" | "none", "suggestions": [...], "evidence": {"gcps", "cross_validation",
"coverage", "plausibility", "tiles", "significance", "do_no_harm", "similarity", "thresholds"}}``; the top-level
``status`` repeats ``verdict["status"]``.

``solution`` holds everything :func:`ufm_coreg.api.apply_solution` needs to warp another band or
file of the same acquisition exactly like the moving image: the work grid, ``T.to_dict()``, the
moving raster's grid (CRS, geotransform, size; a file to re-apply to must be on it) and the output
grid (the reference grid).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .grid import GridSpec

__all__ = ["REPORT_FORMAT", "REPORT_VERSION", "Solution", "to_jsonable", "write_json", "load_solution"]

REPORT_FORMAT = "ufm-coreg-report"
REPORT_VERSION = 1


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays converted, NaN/inf -> None, paths -> str."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int)):
        return obj
    return str(obj)


def write_json(path, obj: dict) -> None:
    """Write ``obj`` as indented JSON (the caller gives a temporary path; see AtomicOutputs)."""
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(to_jsonable(obj), fh, indent=2)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())


@dataclass(frozen=True)
class Solution:
    """A fitted co-registration that can be re-applied: ``T`` on ``work_grid``, for rasters on
    ``moving_grid``, written onto ``output_grid``."""

    work_grid: GridSpec
    transform: dict
    moving_grid: GridSpec
    output_grid: GridSpec

    def T(self):
        from .transforms import Transform

        return Transform.from_dict(self.transform)

    def to_dict(self) -> dict:
        return {
            "work_grid": self.work_grid.to_dict(),
            "transform": self.transform,
            "moving_grid": self.moving_grid.to_dict(),
            "output_grid": self.output_grid.to_dict(),
            "direction": "transform maps reference work-grid pixels to moving work-grid pixels",
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Solution":
        return cls(
            GridSpec.from_dict(d["work_grid"]),
            dict(d["transform"]),
            GridSpec.from_dict(d["moving_grid"]),
            GridSpec.from_dict(d["output_grid"]),
        )


def load_solution(source) -> Solution:
    """The :class:`Solution` in a report (a path to the JSON file or the dict itself)."""
    if isinstance(source, dict):
        report, name = source, "the report"
    else:
        p = Path(os.fspath(source))
        if not p.exists():
            raise InputError(f"solution report not found: {p}; give the .report.json written by ufm-coreg")
        try:
            report = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{p} is not a JSON report ({exc}); give the .report.json written by ufm-coreg") from exc
        name = str(p)
    if not isinstance(report, dict) or report.get("format") != REPORT_FORMAT:
        raise InputError(f"{name} is not a ufm-coreg report; give the .report.json written by ufm-coreg")
    sol = report.get("solution")
    if not sol:
        raise InputError(
            f"{name} holds no solution (the run did not succeed: status {report.get('status')!r}); "
            "re-run the co-registration first"
        )
    try:
        return Solution.from_dict(sol)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"the solution in {name} is incomplete ({exc}); re-run the co-registration") from exc
