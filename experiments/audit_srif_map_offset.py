"""Is SRIF Optical-Map's identity truth exact? The shift that best aligns each pair's two images.

SRIF's Optical-Map pairs are distributed pixel-aligned (identity ground truth). For each pair this
finds, independently of any matcher, the integer shift within ± ``--radius`` px that best correlates
the gradient magnitudes of the two images (Gaussian σ 1.5, Sobel; zero-mean, unit-variance; the
central part of image 1 against shifted windows of image 2), refined by a parabola through the peak
in x and in y. A positive ``dy`` means image 2 shows image 1's content ``dy`` px lower.

    python experiments/audit_srif_map_offset.py --train-every 10 --json OUT.json
    python experiments/audit_srif_map_offset.py --train-every 0 --matcher-offsets   # + the UFM matcher's view

``--matcher-offsets`` adds, for every SRIF category but Optical-SAR in the product regime (seed 0),
the median offset of the default UFM matcher's matches from the truth (truth − match, over the
matches within 5 px of it, per pair; then the median over the pairs): a category whose truth is exact
shows a few tenths of a pixel.

Prints one line per pair and the median shift of the validation pairs (141–160) and of the training
pairs audited (every ``--train-every``-th of 1–140). Reads the data folder only (``UFM_COREG_DATA`` or
``../shared/data``). The map/optical gradient correlation is weak (peak NCC about 0.05), so single pairs
say little; the medians say whether the truth carries a common offset.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from audit_srif_gt import edges  # noqa: E402  (the GT audit's gradient magnitude: σ 1.5, Sobel)


def gradient_magnitude(img: np.ndarray) -> np.ndarray:
    """Zero-mean, unit-variance gradient magnitude of a grey or RGB image (RGB: its mean)."""
    a = img.astype(np.float32)
    if a.ndim == 3:
        a = a.mean(axis=2)
    g = edges(a)
    return (g - g.mean()) / (g.std() + 1e-6)


def _vertex(v: np.ndarray, i: int) -> float:
    if 0 < i < len(v) - 1:
        d = v[i - 1] - 2 * v[i] + v[i + 1]
        if d != 0:
            return i + 0.5 * (v[i - 1] - v[i + 1]) / d
    return float(i)


def best_shift(img1: np.ndarray, img2: np.ndarray, radius: int = 6) -> tuple[float, float, float]:
    """``(dx, dy, ncc)``: image 2 shows image 1's content at ``p + (dx, dy)`` (same-size images)."""
    g1, g2 = gradient_magnitude(img1), gradient_magnitude(img2)
    h, w = g1.shape
    r = int(radius)
    c = g1[r:h - r, r:w - r]
    S = np.empty((2 * r + 1, 2 * r + 1))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            S[dy + r, dx + r] = float(np.mean(c * g2[r + dy:h - r + dy, r + dx:w - r + dx]))
    iy, ix = np.unravel_index(int(np.argmax(S)), S.shape)
    return _vertex(S[iy], int(ix)) - r, _vertex(S[:, ix], int(iy)) - r, float(S.max())


def matcher_offsets(categories=("Optical-Infrared", "Optical-Depth", "Optical-Map", "Optical-Optical", "Nighttime"),
                    seed: int = 0, within: float = 5.0) -> dict:
    """{category: (median dx, median dy, median |offset|, pairs)} of the default UFM matcher's matches
    from the product-regime truth (see the module doc)."""
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.geo.homography import apply_homography
    from ufm_coreg.eval.pairs import make_pair_set

    m = build_matcher("ufm")
    out = {}
    for cat in categories:
        per = []
        for spec in make_pair_set("srif-product", seed=seed, categories=[cat]):
            p = spec.load()
            r = m.match(p.image0, p.image1, tuple(p.modalities), p.mask0, p.mask1)
            if len(r) < 8:
                continue
            d = apply_homography(p.H_gt, r.keypoints0) - r.keypoints1
            near = np.linalg.norm(d, axis=1) < within
            if near.sum() >= 8:
                per.append(np.median(d[near], axis=0))
        if per:
            a = np.array(per)
            out[cat] = (float(np.median(a[:, 0])), float(np.median(a[:, 1])),
                        float(np.median(np.linalg.norm(a, axis=1))), len(per))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--radius", type=int, default=6, help="largest shift searched (px)")
    ap.add_argument("--train-every", type=int, default=10, help="audit every N-th training pair (1-140); 0: none")
    ap.add_argument("--matcher-offsets", action="store_true",
                    help="also the UFM matcher's median offset from the truth per SRIF category (product regime)")
    ap.add_argument("--json", type=Path, help="write the per-pair rows here")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from ufm_coreg.datasets import srif_pairs

    rows = []
    for p in srif_pairs(None, ["Optical-Map"]):
        val = p.index >= 141
        if not val and (args.train_every <= 0 or p.index % args.train_every):
            continue
        A = np.asarray(p.A, np.float64)
        if not (np.allclose(A[:2, :2], np.eye(2), atol=1e-6) and np.allclose(A[:2, 2], 0, atol=1e-6)):
            print(f"pair {p.index}: truth is not the identity, skipped", file=sys.stderr)
            continue
        a, b = p.load()
        if a.shape[:2] != b.shape[:2]:
            print(f"pair {p.index}: images differ in size, skipped", file=sys.stderr)
            continue
        dx, dy, ncc = best_shift(a, b, args.radius)
        rows.append({"pair": p.index, "split": "val" if val else "train", "dx": dx, "dy": dy, "ncc": ncc})
        print(f"pair {p.index:3d} ({rows[-1]['split']:5s}) dx {dx:+.2f} dy {dy:+.2f} px  peak NCC {ncc:.3f}")
    for split in ("val", "train"):
        sel = [r for r in rows if r["split"] == split]
        if sel:
            d = np.array([(r["dx"], r["dy"]) for r in sel])
            print(f"{split}: {len(sel)} pairs, median shift dx {np.median(d[:, 0]):+.2f} dy {np.median(d[:, 1]):+.2f} px "
                  f"(dy quartiles {np.percentile(d[:, 1], 25):+.2f} .. {np.percentile(d[:, 1], 75):+.2f})")
    offsets = {}
    if args.matcher_offsets:
        offsets = matcher_offsets()
        for cat, (dx, dy, norm, n) in offsets.items():
            print(f"UFM matches vs truth, {cat}: median offset (truth - match) dx {dx:+.2f} dy {dy:+.2f} px, "
                  f"median |offset| {norm:.2f} px ({n} pairs)")
    if args.json:
        args.json.write_text(json.dumps({"pairs": rows, "matcher_offsets": offsets}, indent=1))
    return 0 if rows else 1


if __name__ == "__main__":
    raise SystemExit(main())
