"""The UFM matcher on small pairs: six BigEarthNet patches moved as the scene-disjoint split moves them.

Each of the six BigEarthNet patches (120 px, Sentinel-2 red B04 = image0, Sentinel-1 VV = image1) is
made into a product-regime pair (:func:`ufm_coreg.eval.pairs.product_pair`: VV resampled onto the red
band and moved by a random similarity ≤ 5°, ≤ 5 %, ≤ 30 px) for each seed; the mismatched pairs put
one patch's red band against the next patch's VV (seed 0). Each pair is matched and scored as the
evaluation scores it (corner error of a MAGSAC++ homography at 3 px on the matches), for the fits a
small pair uses (``--fits``, :data:`ufm_coreg.matching.ufm.SMALL_MODEL`) and the correlation
hypothesis's lattice (``--lattice TEMPLATE/STEP/ACCEPT_STEP``). Four of the six patches are in the
shipped weights' training data; the correlation hypothesis and the fits learn nothing.

    python experiments/study_small_pairs.py --fits similarity homography --json OUT.json
    python experiments/study_small_pairs.py --lattice 32/8/16 64/16/24
    PYTHONPATH=BASE_CHECKOUT python experiments/study_small_pairs.py --as-is    # before
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _pairs(seeds):
    from ufm_coreg import datasets as D
    from ufm_coreg.eval.pairs import _read_band, product_pair

    bands = []
    for d1, d2 in D.bigearthnet_patches(None, "all"):
        red, vv = next(d2.glob("*_B04.tif")), next(d1.glob("*_VV.tif"))
        bands.append((d1.name.split("_", 5)[-1], _read_band(red, 1), _read_band(vv, 1)))
    for i, (name, (a, va), (b, vb)) in enumerate(bands):
        for s in seeds:
            yield "true", f"{name}/seed{s}", product_pair("study", "small", name, a, va, b, vb, np.eye(3),
                                                         ("optical", "sar"), s)
    for i, (name, (a, va), _) in enumerate(bands):
        other, _, (b, vb) = bands[(i + 1) % len(bands)]
        yield "mismatched", f"{name}x{other}", product_pair("study", "small", name, a, va, b, vb, np.eye(3),
                                                           ("optical", "sar"), 0)


def _corner_error(res, H_gt, shape) -> float:
    from ufm_coreg.geo.homography import apply_homography, estimate_homography

    if len(res) < 4:
        return float("inf")
    H, _ = estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)
    if H is None:
        return float("inf")
    h, w = shape
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    return float(np.linalg.norm(apply_homography(H, c) - apply_homography(H_gt, c), axis=1).mean())


def _shift(p) -> dict:
    """The whole-image correlation of the pair (:func:`~ufm_coreg.matching.structural.masked_shift`,
    ± 32 px) against the truth's displacement at the reference's centre."""
    from ufm_coreg.geo.homography import apply_homography
    from ufm_coreg.matching.structural import StructuralMatcher, masked_shift

    sm = StructuralMatcher()
    v0 = np.ones(p.image0.shape[:2], bool) if p.mask0 is None else p.mask0
    v1 = np.ones(p.image1.shape[:2], bool) if p.mask1 is None else p.mask1
    d, ncc, distinct = masked_shift(sm.features(p.image0, p.modalities[0], v0),
                                    sm.features(p.image1, p.modalities[1], v1), 32)
    h, w = v1.shape
    c = np.array([[(w - 1) / 2, (h - 1) / 2]])
    truth = (c - apply_homography(p.H_gt, c))[0]
    return {"shift_error": round(float(np.linalg.norm(d - truth)), 2), "distinctiveness": round(distinct, 3)}


def _summary(errors) -> dict:
    e = np.asarray(errors, np.float64)
    auc = {f"auc@{t}": round(float(np.mean(np.clip(1 - e / t, 0, 1))) * 100, 1) for t in (3, 5, 10)}
    return {"pairs": int(len(e)), "within_10": int((e < 10).sum()), "within_5": int((e < 5).sum()), **auc}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fits", nargs="+", default=["similarity"], choices=["similarity", "affine", "homography"])
    ap.add_argument("--lattice", nargs="+", default=None, help="TEMPLATE/STEP/ACCEPT_STEP of the correlation "
                    "hypothesis's guided pass (default: the module's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--as-is", action="store_true", help="the matcher as installed, no fits or lattice set "
                    "(a checkout without the small-pair steps, for a before/after)")
    args = ap.parse_args(argv)

    from ufm_coreg.matching import ufm as U

    matcher = U.Matcher.from_pretrained(device="cpu", threads=args.threads)
    pairs = list(_pairs(args.seeds))
    try:
        shifts = {name: _shift(p) for _, name, p in pairs}
    except ImportError:  # a checkout without masked_shift (--as-is)
        shifts = {name: {} for _, name, p in pairs}
    default = None if args.as_is else (U.CORRELATION_TEMPLATE, U.CORRELATION_STEP, U.CORRELATION_ACCEPT_STEP)
    lattices = [tuple(int(v) for v in s.split("/")) for s in args.lattice] if args.lattice else [default]
    out = []
    try:
        for fits in (["as-is"] if args.as_is else args.fits):
            for lattice in lattices:
                if not args.as_is:
                    U.SMALL_MODEL = fits
                    U.CORRELATION_TEMPLATE, U.CORRELATION_STEP, U.CORRELATION_ACCEPT_STEP = lattice
                rows = []
                for kind, name, p in pairs:
                    t0 = time.perf_counter()
                    res = matcher.match(p.image0, p.image1, p.modalities, p.mask0, p.mask1)
                    rows.append({"kind": kind, "pair": name, "matches": len(res),
                                 "hypothesis": res.extras.get("hypothesis"),
                                 "corner_error": round(_corner_error(res, p.H_gt, p.image1.shape[:2]), 2),
                                 "seconds": round(time.perf_counter() - t0, 3), **shifts[name]})
                run = {"fits": fits, "lattice": "/".join(map(str, lattice or ())), "rows": rows,
                       **{kind: _summary([r["corner_error"] for r in rows if r["kind"] == kind])
                          for kind in ("true", "mismatched")}}
                out.append(run)
                print(f"fits {fits:10s} lattice {run['lattice']:9s} true {run['true']}  mismatched "
                      f"{run['mismatched']}", flush=True)
    finally:
        if default is not None:
            U.SMALL_MODEL = "similarity"
            U.CORRELATION_TEMPLATE, U.CORRELATION_STEP, U.CORRELATION_ACCEPT_STEP = default
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
