"""The run's report (``report.json``) and the metadata tags of the aligned raster.

:func:`build_report` assembles the report from the run state (the verdict stage calls it, for a
fitted run and for one refused before any fit); :func:`tile_rows` are its per-tile rows (also the
tile map's); :func:`result_tags` say in the raster how it was made. The layout is documented in
:mod:`ufm_coreg.geo.report`.
"""
from __future__ import annotations

from .state import RunState

__all__ = ["build_report", "tile_rows", "result_tags", "crs_str"]


def tile_rows(s: RunState, final_set) -> list[dict]:
    """One row per tile: window, valid fraction, status, matches and the GCPs of ``final_set`` in it."""
    kept_per_tile: dict[int, int] = {}
    for tid in final_set.tile_id.tolist():
        kept_per_tile[tid] = kept_per_tile.get(tid, 0) + 1
    rows = []
    for t in s.tiles:
        status, est = s.statuses[t.id]
        r = s.results.get(t.id)
        row = {"id": t.id, "window": t.to_dict(), "valid_fraction_estimate": round(est, 4)}
        if r is not None:
            row.update(status=r.status, valid_fraction=round(r.valid_fraction, 4), n_matches=r.n_matches,
                       n_kept=kept_per_tile.get(t.id, 0), seconds=round(r.seconds_read + r.seconds_match, 4))
        else:
            row.update(status=status, n_matches=0, n_kept=0)
        rows.append(row)
    return rows


def build_report(s: RunState, applied, final_set, n_after: int, fit_rep: dict, accuracy: dict, rows) -> dict:
    """The report dict of the run; ``applied``: the transform the output is written with (None: no
    solution), ``final_set``: the GCPs the fit kept, ``n_after``: the GCPs after the filters."""
    from ..geo.report import REPORT_FORMAT, REPORT_VERSION, Solution

    cfg, grid, mcfg = s.cfg, s.grid, s.cfg.matching
    solution = Solution(grid, applied.to_dict(), s.mov_grid, s.ref_grid).to_dict() if applied is not None else None
    sides = {side: {"modality": c.name, "source": c.source, "reason": c.reason} for side, c in s.sides.items()}
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "status": s.verdict.status,
        "inputs": {"moving": {**s.mov.summary(), "bands": list(s.mov_bands.bands), "band_choice": s.mov_bands.reason},
                   "reference": {**s.ref.summary(), "bands": list(s.ref_bands.bands),
                                 "band_choice": s.ref_bands.reason}},
        "modalities": {"moving": sides["moving"], "reference": sides["reference"]},
        "work_grid": {**grid.to_dict(), **dict(s.grid_info), "crs": crs_str(grid.crs_wkt)},
        "matcher": {"name": s.matcher_name, "reason": s.matcher_reason, "weights": mcfg.weights,
                    "device": mcfg.device, "options": dict(s.spec.options), "executor": s.executor_name},
        "masks": s.masks.report if s.masks else None,
        "coarse_search": s.coarse,
        "rotation_search": s.rotation,
        "pair_search": s.pair_searched or None,
        "tiles": {"n_total": len(s.tiles), "n_selected": len(s.selected),
                  "n_matched": sum(1 for r in s.results.values() if r.n_matches),
                  "tile_size": cfg.tiling.tile_size, "tile_overlap": cfg.tiling.tile_overlap, "items": rows},
        "gcps": {"n_raw": s.n_raw, "n_after_filters": n_after, "n_final": len(final_set), "stages": s.stages},
        "fit": fit_rep,
        "accuracy": accuracy,
        "timings": {},
        "outputs": {},
        "verdict": s.verdict.to_dict(),
        "config": cfg.to_dict() if isinstance(mcfg.matcher, str) else None,
        "solution": solution,
    }


def result_tags(report: dict) -> dict:
    """Dataset metadata of an aligned raster that says how it was made: ``UFM_COREG_VERDICT``
    (aligned, aligned-with-warnings, refused) and, for a ``--force`` output, ``UFM_COREG_FORCED=YES``
    with the first reason of the refusal."""
    verdict = report.get("verdict") or {}
    tags = {"UFM_COREG_VERDICT": str(verdict.get("status") or report.get("status"))}
    if report.get("forced"):
        tags["UFM_COREG_FORCED"] = "YES"
        reasons = verdict.get("reasons") or []
        if reasons:
            tags["UFM_COREG_REFUSED_BECAUSE"] = str(reasons[0])
    return tags


def crs_str(wkt: str) -> str:
    """``EPSG:n`` when the CRS has an EPSG code, else its name."""
    from pyproj import CRS

    c = CRS.from_wkt(wkt)
    epsg = c.to_epsg()
    return f"EPSG:{epsg}" if epsg else c.name
