"""Run AROSICS (global COREG or COREG_LOCAL) on one pair and map check points through its correction.

Runs in a separate Python that has ``arosics`` and GDAL's bindings (``docs/benchmarks.md`` has the
recipe); it never imports ufm_coreg. Called by ``bench_scenes.py``:

    PYTHON arosics_runner.py --version
    PYTHON arosics_runner.py '{"mode": "global"|"local", "reference": ..., "moving": ...,
                               "nodata": [ref, mov], "points": [[X, Y], ...], "grid_res": 40, "window": 128}'

Prints one JSON line: ``success``, ``seconds`` (AROSICS alone), ``mapped`` (for every check point X in
the reference map coordinates: where AROSICS says that content lies in the moving raster's current
georeferencing) and diagnostics. Global: the corrected geotransform is the old one with its origin
moved by AROSICS's map shift, so ``mapped = gt_old(gt_new⁻¹(X))``. Local: AROSICS warps the moving
image with its tie points as GDAL GCPs through GDAL's thin-plate-spline transformer
(``DESHIFTER`` -> ``warp_ndarray(..., tps=True)``); the same transformer is built here from the same
GCPs and applied destination -> source to the check points.
"""
from __future__ import annotations

import json
import sys
import time
import warnings


def _gt_apply(gt, px, py):
    return gt[0] + px * gt[1] + py * gt[2], gt[3] + px * gt[4] + py * gt[5]


def _gt_inverse(gt, X, Y):
    det = gt[1] * gt[5] - gt[2] * gt[4]
    dx, dy = X - gt[0], Y - gt[3]
    return (gt[5] * dx - gt[2] * dy) / det, (-gt[4] * dx + gt[1] * dy) / det


def run_global(a: dict) -> dict:
    from arosics import COREG

    t = time.perf_counter()
    cr = COREG(a["reference"], a["moving"], nodata=tuple(a["nodata"]), max_shift=a.get("max_shift", 5),
               q=True, progress=False)
    cr.calculate_spatial_shifts()
    secs = time.perf_counter() - t
    if not cr.success:
        return {"success": False, "seconds": secs, "error": "COREG found no reliable shift"}
    gt_old = list(cr.shift.gt)
    gt_new = list(gt_old)
    gt_new[0] += cr.x_shift_map
    gt_new[3] += cr.y_shift_map
    mapped = []
    for X, Y in a["points"]:
        px, py = _gt_inverse(gt_new, X, Y)
        mapped.append(list(_gt_apply(gt_old, px, py)))
    return {"success": True, "seconds": secs, "mapped": mapped, "shift_px": [cr.x_shift_px, cr.y_shift_px],
            "shift_map": [cr.x_shift_map, cr.y_shift_map], "reliability": float(getattr(cr, "shift_reliability", float("nan")))}


def run_local(a: dict) -> dict:
    from arosics import COREG_LOCAL
    from osgeo import gdal

    t = time.perf_counter()
    w = int(a.get("window", 256))
    cl = COREG_LOCAL(a["reference"], a["moving"], grid_res=a["grid_res"], window_size=(w, w),
                     nodata=tuple(a["nodata"]), max_shift=a.get("max_shift", 5), CPUs=a.get("cpus", 1),
                     q=True, progress=False)
    cl.calculate_spatial_shifts()
    secs = time.perf_counter() - t
    tbl = cl.CoRegPoints_table
    n_total = int(len(tbl))
    gcps = cl.coreg_info.get("GCPList") or []
    if len(gcps) < 3:
        return {"success": False, "seconds": secs, "error": f"{len(gcps)} valid tie points of {n_total}",
                "n_total": n_total}
    ds = gdal.Open(a["moving"])
    gt_old = ds.GetGeoTransform()
    mem = gdal.GetDriverByName("MEM").Create("", ds.RasterXSize, ds.RasterYSize, 1, gdal.GDT_Byte)
    mem.SetGCPs(gcps, ds.GetProjection())
    tr = gdal.Transformer(mem, None, ["METHOD=GCP_TPS"])
    pts, ok = tr.TransformPoints(1, [(float(X), float(Y), 0.0) for X, Y in a["points"]])  # georef -> pixel/line
    mapped = [list(_gt_apply(gt_old, p[0], p[1])) for p in pts]
    return {"success": True, "seconds": secs, "mapped": mapped, "n_points": len(gcps), "n_total": n_total,
            "all_transformed": bool(all(ok))}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--version":
        import arosics
        from osgeo import gdal

        print(f"arosics {arosics.__version__}, GDAL {gdal.__version__}")
        return 0
    a = json.loads(argv[0])
    warnings.simplefilter("ignore")
    try:
        out = run_global(a) if a["mode"] == "global" else run_local(a)
    except Exception as exc:  # report AROSICS's own failure as a result, not a crash
        out = {"success": False, "error": f"{type(exc).__name__}: {exc}"}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
