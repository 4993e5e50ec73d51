"""The two-motion split (geo.filtering.exclude_second_motion) on the cloudy Landsat-8 pairs.

Runs the engine with its default settings on the benchmark's cases (benchmarks/bench_scenes.py:
the same rasters, warps and check points), takes the GCPs it kept, looks for a second motion,
refits the transform on the ground group (the kind chosen by the same spatial cross-validation),
and scores the engine's answer and the refit against the known warp at the check points.

    python experiments/study_two_motions.py [--cases l8c-nir-red ...] [--warps none shift ...]
        [--engine-options '{"cloud_screen": "none"}'] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def run(case, warp, root, work, options):
    import bench_scenes as B
    from ufm_coreg.api import coregister
    from ufm_coreg.errors import CoregistrationError
    from ufm_coreg.geo.filtering import exclude_second_motion
    from ufm_coreg.geo.grid import GridSpec
    from ufm_coreg.geo.transforms import select_transform

    prep = B.prepare(case, warp, root, work / f"{case.name}_{warp}")
    t = time.perf_counter()
    kw = dict(matcher="auto", transform="auto", moving_modality=case.modalities[0],
              reference_modality=case.modalities[1], force=True, **{**case.engine, **options})
    try:
        res = coregister(prep.moving, prep.reference, **kw)
    except CoregistrationError as exc:
        res = exc.result
    secs = time.perf_counter() - t
    W = GridSpec.from_dict(res.report["work_grid"])

    def score(T):
        return B.error_stats(prep.errors(lambda X: W.to_map(T(W.to_pixel(X)))))["rmse_px"]

    verdict = res.report.get("verdict", {})
    applied = res.applied_transform if res.applied_transform is not None else res.transform
    row = {"case": case.name, "warp": warp, "verdict": verdict.get("status"), "applied": verdict.get("applied"),
           "engine_kind": res.transform.kind, "engine_rmse_px": score(applied), "fit_rmse_px": score(res.transform),
           "n_gcps": len(res.gcps), "seconds": round(secs, 1),
           "cv_rmse_px": res.report.get("fit", {}).get("cv_rmse_px"),
           "region_check": res.report.get("fit", {}).get("region_check")}
    kept, entry = exclude_second_motion(res.gcps)
    row["split"] = {k: v for k, v in entry.items() if k != "bbox"}
    if entry["found"]:
        T, rep = select_transform(kept.ref_xy, kept.mov_xy, kept.weights())
        row.update(split_kind=T.kind, split_rmse_px=score(T))
    else:
        row.update(split_kind=res.transform.kind, split_rmse_px=row["fit_rmse_px"])
    return row


def main(argv=None):
    import bench_scenes as B

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["l8c-nir-red", "l8c-swir-red", "l8c-pan-red"])
    ap.add_argument("--warps", nargs="+", default=["none", "shift", "affine", "poly2"])
    ap.add_argument("--engine-options", default="{}")
    ap.add_argument("--data", default="/work/shared/data")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    by = {c.name: c for c in B.CASES}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases:
            for warp in args.warps:
                r = run(by[name], warp, Path(args.data), Path(tmp), json.loads(args.engine_options))
                rows.append(r)
                s = r["split"]
                print(f"{r['case']:>13} {r['warp']:>6}: engine {r['verdict']:>22} ({r['applied']}) {r['engine_kind']:>5} "
                      f"{r['engine_rmse_px']:.3f} px (fit {r['fit_rmse_px']:.3f}); split "
                      f"{'found' if s['found'] else 'none':>5} "
                      + (f"{s['n_excluded']}/{s['in']} GCPs, offset {s['offset_norm_px']:.2f} px, "
                         f"area {s['area_fraction']:.2f}; " if s["found"] else "")
                      + f"refit {r['split_kind']} {r['split_rmse_px']:.3f} px  [{r['seconds']} s]", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return rows


if __name__ == "__main__":
    main()
