"""Where independent matchers agree with each other and not with SRIF's ground truth.

A second audit of the ``gt_<i>.txt`` files (the first, ``audit_srif_gt.py``, scores the GT warp by
gradient correlation against an exhaustive similarity search). Here each product-regime validation
pair (``ufm_coreg.eval.pairs.srif_product_pairs``: the pair re-warped by its own GT so that a small
similarity is left) is matched by several matchers that share nothing (by default the UFM matcher
and AKAZE: a learned network with CFOG templates, and binary local features); each gets a MAGSAC
fit (3 px) of the GT's own model, a similarity (``--model``; a full homography's perspective terms
extrapolate a few pixels of noise into tens at the corners, which would hide agreement). A pair is

- ``contradicted`` when at least two matchers, each with ≥ ``--min-inliers`` inliers, agree with
  each other within ``--agree`` px (mean corner distance between their homographies) and their
  consensus is more than ``--far`` px from the GT;
- ``confirmed`` when two such matchers agree with each other and with the GT within ``--agree`` px;
- ``undetermined`` otherwise (no two confident matchers agree).

Two unrelated methods agreeing on the same wrong homography by chance is very unlikely; the GT
being a few pixels off is what it suggests (confirm by eye: ``--figure DIR`` writes, per
contradicted pair, the moving image beside the reference warped back by the GT and by the consensus).

    python experiments/audit_srif_consensus.py --categories Optical-Optical --json OUT.json --markdown OUT.md
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from itertools import combinations
from pathlib import Path

import numpy as np

from ufm_coreg.eval.metrics import corner_error

AGREE_PX, FAR_PX, MIN_INLIERS = 3.0, 10.0, 15


def verdict(estimates: dict, H_gt, shape, agree: float = AGREE_PX, far: float = FAR_PX,
            min_inliers: int = MIN_INLIERS) -> tuple[str, dict]:
    """``estimates``: matcher -> (H or None, inlier count). Returns (verdict, details) where details
    holds the agreeing pair, their distance and the consensus's distance to the GT."""
    ok = {n: H for n, (H, k) in estimates.items() if H is not None and k >= min_inliers}
    best = None
    for a, b in combinations(sorted(ok), 2):
        d = corner_error(ok[a], ok[b], shape)
        if d <= agree and (best is None or d < best[2]):
            best = (a, b, d)
    if best is None:
        return "undetermined", {}
    a, b, d = best
    to_gt = 0.5 * (corner_error(ok[a], H_gt, shape) + corner_error(ok[b], H_gt, shape))
    det = {"agree": [a, b], "between_px": round(d, 2), "to_gt_px": round(to_gt, 2)}
    if to_gt > far:
        return "contradicted", det
    if to_gt <= agree:
        return "confirmed", det
    return "undetermined", det


def verdict_table(rows, kinds, flagged: str, value) -> str:
    """Markdown: per category, the pairs and the count of each verdict of ``kinds``; the last column,
    titled ``flagged``, lists the pairs of the second verdict with ``value(row)``."""
    lines = [f"| category | pairs | {' | '.join(kinds)} | {flagged} |", "|---|---:|" + "---:|" * len(kinds) + "---|"]
    for cat in dict.fromkeys(r["category"] for r in rows):
        rr = [r for r in rows if r["category"] == cat]
        counts = " | ".join(str(sum(r["verdict"] == k for r in rr)) for k in kinds)
        bad = ", ".join(f"{r['pair']} ({value(r)})" for r in rr if r["verdict"] == kinds[1])
        lines.append(f"| {cat} | {len(rr)} | {counts} | {bad or '–'} |")
    return "\n".join(lines)


def _figure(pair, H_cons, path: Path) -> None:
    import cv2

    h, w = pair.image0.shape[:2]
    gray = lambda x: x if x.ndim == 2 else cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)  # noqa: E731
    a = gray(pair.image0)
    panels = [a]
    for H in (pair.H_gt, H_cons):
        back = gray(cv2.warpPerspective(pair.image1, H, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR))
        panels.append((a.astype(np.uint16) // 2 + back.astype(np.uint16) // 2).astype(np.uint8))
    cv2.imwrite(str(path), np.hstack(panels))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--categories", nargs="+", default=["Optical-Optical"])
    ap.add_argument("--matchers", default="ufm,akaze")
    ap.add_argument("--limit", type=int, default=None, help="at most N validation pairs per category")
    ap.add_argument("--agree", type=float, default=AGREE_PX)
    ap.add_argument("--far", type=float, default=FAR_PX)
    ap.add_argument("--min-inliers", type=int, default=MIN_INLIERS)
    ap.add_argument("--model", choices=["similarity", "affine", "homography"], default="similarity")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--markdown", type=Path)
    ap.add_argument("--figure", type=Path, help="folder for a figure per contradicted pair")
    args = ap.parse_args(argv)

    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.geo.homography import estimate_homography
    from ufm_coreg.eval.pairs import srif_product_pairs

    names = [n.strip() for n in args.matchers.split(",") if n.strip()]
    if len(names) < 2:
        ap.error("give at least two matchers")
    matchers = {n: build_matcher(n) for n in names}
    rows = []
    t0 = time.perf_counter()
    for spec in srif_product_pairs(categories=args.categories, limit=args.limit):
        pair = spec.load()
        shape = pair.image0.shape[:2]
        est = {}
        for n, m in matchers.items():
            r = m.match(pair.image0, pair.image1, tuple(pair.modalities), pair.mask0, pair.mask1)
            H, inl = estimate_homography(r.keypoints0, r.keypoints1, "magsac", 3.0, model=args.model)
            est[n] = (H, int(inl.sum()))
        v, det = verdict(est, pair.H_gt, shape, args.agree, args.far, args.min_inliers)
        row = {"category": spec.category, "pair": spec.id, "verdict": v, **det,
               "gt_error_px": {n: round(corner_error(H, pair.H_gt, shape), 2) for n, (H, _) in est.items()},
               "inliers": {n: k for n, (_, k) in est.items()}}
        rows.append(row)
        print(json.dumps(row), flush=True)
        if v == "contradicted" and args.figure:
            args.figure.mkdir(parents=True, exist_ok=True)
            _figure(pair, est[det["agree"][0]][0], args.figure / f"{spec.category}-{spec.id}.jpg")
    table = verdict_table(rows, ("confirmed", "contradicted", "undetermined"),
                          "contradicted pairs (consensus − GT, px)", lambda r: f"{r['to_gt_px']:.0f}")
    print(table)
    print(f"{time.perf_counter() - t0:.0f} s, matchers {names}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "pairs": rows}, indent=1))
    if args.markdown:
        args.markdown.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
