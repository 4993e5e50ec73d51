"""Template-level benchmark of the structural (CFOG) matcher on real Sentinel-1 / Sentinel-2 pairs.

For each same-grid pair of the shared data (Sen1Floods11 S1 VV / S2 red B4, GeFolki S1 / S2,
SEN12MS-CR VV / red B4 x 2) the S1 band is shifted by a known sub-pixel amount (Lanczos-4, reflected
borders) and matched against the S2 band by the structural and the classical matcher, one 512² or
smaller tile each. Printed per pair and matcher: matches, the pair's own S1/S2 offset (the median
displacement measured on the *unshifted* pair), the median deviation of the shifted pair's
displacements from shift + offset, the share within 1 px of it, and the seconds per tile. Then the
sub-pixel locking of the structural matcher: the median error over a sweep of fractional shifts,
each template against itself on the unshifted pair.

    python benchmarks/bench_structural.py [--data DIR] [--template-size 96]

Not a test (tests/geo/test_structural.py asserts the core of it); prints numbers only.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

SHIFT = (3.37, -2.61)


def pairs(root: Path):
    """(name, S1 VV, S2 red) of the same-grid S1/S2 pairs that exist under ``root``."""
    import rasterio

    spec = [
        ("sen1floods11", "s1s2/sen1floods11/S1/Spain_7370579_S1Hand.tif", 1,
         "s1s2/sen1floods11/S2/Spain_7370579_S2Hand.tif", 4),
        ("gefolki", "more/gefolki_onera_eval/S1S2/S1_patch11_sar.tif", 1,
         "more/gefolki_onera_eval/S1S2/S2_patch11_opt.tif", 1),
        ("sen12ms-cr 1", "more/glfcr_sen12mscr/s1/ROIs1970_fall_139_p839.tif", 1,
         "more/glfcr_sen12mscr/s2_cloudfree/ROIs1970_fall_139_p839.tif", 4),
        ("sen12ms-cr 2", "more/glfcr_sen12mscr/s1/ROIs2017_winter_112_p797.tif", 1,
         "more/glfcr_sen12mscr/s2_cloudfree/ROIs2017_winter_112_p797.tif", 4),
    ]
    for name, s1, b1, s2, b2 in spec:
        if not (root / s1).exists() or not (root / s2).exists():
            continue
        with rasterio.open(root / s1) as a, rasterio.open(root / s2) as b:
            vv = a.read(b1).astype(np.float32)
            red = b.read(b2).astype(np.float32)
        vv[~np.isfinite(vv)] = float(np.nanmedian(vv))
        yield name, vv, red


def shift(img: np.ndarray, d) -> np.ndarray:
    import cv2

    h, w = img.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(img, gx - np.float32(d[0]), gy - np.float32(d[1]), cv2.INTER_LANCZOS4,
                     borderMode=cv2.BORDER_REFLECT)


def main(argv=None) -> int:
    from ufm_coreg.datasets import data_root
    from ufm_coreg.matching.classical import ClassicalMatcher
    from ufm_coreg.matching.structural import StructuralMatcher

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="shared data folder (default: UFM_COREG_DATA or ../shared/data)")
    ap.add_argument("--template-size", type=int, default=96, help="the structural matcher's template side (default 96)")
    args = ap.parse_args(argv)
    root = args.data or data_root()
    if root is None:
        print("shared data folder not found: set UFM_COREG_DATA or pass --data", file=sys.stderr)
        return 2
    d = np.array(SHIFT)
    print(f"known shift {SHIFT} px; deviation = displacement - shift - the pair's own offset")
    print(f"{'pair':14s} {'matcher':10s} {'matches':>7s} {'own offset px':>16s} {'median dev':>10s} "
          f"{'< 1 px':>7s} {'s/tile':>7s}")
    for name, vv, red in pairs(Path(root)):
        for m in (StructuralMatcher(template_size=args.template_size), ClassicalMatcher()):
            base = m.match(vv, red, ("sar", "optical"))
            off = np.median(base.keypoints0 - base.keypoints1, axis=0) if len(base) else np.full(2, np.nan)
            t = time.perf_counter()
            r = m.match(shift(vv, d), red, ("sar", "optical"))
            sec = time.perf_counter() - t
            dev = np.hypot(*(r.keypoints0 - r.keypoints1 - d - off).T) if len(r) else np.zeros(0)
            med = float(np.median(dev)) if len(dev) else float("nan")
            share = float((dev < 1.0).mean()) if len(dev) else 0.0
            print(f"{name:14s} {m.name:10s} {len(r):7d} {f'({off[0]:+.2f}, {off[1]:+.2f})':>16s} {med:10.2f} "
                  f"{share:7.0%} {sec:7.2f}")
    # sub-pixel locking: fractional shifts, Sen1Floods11 (or the first pair found); each template is
    # compared with itself on the unshifted pair (the same reference lattice), so the pair's local
    # offsets and the set of accepted templates drop out
    name, vv, red = next(pairs(Path(root)))
    m = StructuralMatcher(template_size=args.template_size)
    r0 = m.match(vv, red, ("sar", "optical"))
    at0 = {tuple(np.round(k, 1)): k0 - k for k0, k in zip(r0.keypoints0, r0.keypoints1)}
    worst = np.zeros(2)
    for f in np.arange(0.125, 1.0001, 0.125):
        dd = np.array([f, 0.5 * f])
        r = m.match(shift(vv, dd), red, ("sar", "optical"))
        diff = np.array([k0 - k - at0[key] - dd for k0, k in zip(r.keypoints0, r.keypoints1)
                         if (key := tuple(np.round(k, 1))) in at0])
        worst = np.maximum(worst, np.abs(np.median(diff, axis=0)))
    print(f"sub-pixel locking ({name}, fractional shifts 1/8..1 px in x, half of it in y, each template paired "
          f"with itself unshifted): largest median error x {worst[0]:.3f} px, y {worst[1]:.3f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
