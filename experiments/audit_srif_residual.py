"""What SRIF's ground truth leaves misaligned, measured by local phase correlation (no matcher).

A third audit of the ``gt_<i>.txt`` files, for the same-sensor categories where phase correlation
is valid (by default Optical-Optical): each product-regime validation pair
(``ufm_coreg.eval.pairs.srif_product_pairs``) has its moving image warped back onto the fixed
image's grid by the GT; in windows of ``--window`` px every ``--step`` px that are fully valid and
textured, OpenCV's phase correlation (Hanning window) measures the shift the GT leaves there
(windows with a peak response below ``--min-response`` are dropped). The median of those shifts is
the GT's *residual*. A pair is

- ``gt-off`` when at least ``--min-windows`` windows measure a residual above ``--far`` px;
- ``gt-ok`` when they measure at most ``--agree`` px;
- ``undetermined`` otherwise (too few windows, or in between).

No matcher takes part, so this decides the truth independently of what is scored. A median is used,
not a global model fitted to the shifts: on SRIF's aerial Optical-Optical pairs the local shifts
vary across the image (relief, buildings, different views), so no similarity fits most windows.

With ``--score MATCHERS`` each matcher's homography (the evaluation's: MAGSAC++ at 3 px) gets the
evaluation's corner error against the GT and the same residual measure; the summary gives
AUC@3/5/10 and success (< 10 px) on all pairs and on the pairs that are not ``gt-off``, and for the
GT and each matcher the share of measured pairs (>= ``--min-windows`` windows) that the images call
aligned (residual <= ``--agree`` px). The residual is a diagnostic, not the protocol: phase
correlation is one more matcher (the classical matcher uses it too, so its residuals are favoured),
and every headline figure stays on the GT.

    python experiments/audit_srif_residual.py --seed 0 --score ufm,sift,akaze,classical --json OUT.json
    python experiments/audit_srif_residual.py --split train --json OUT.json   # the training pairs' truth

Reads the data folder only (``UFM_COREG_DATA`` or ``../shared/data``); about 2 min with those four
matchers on the 20 Optical-Optical pairs of one seed on this project's 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from audit_srif_consensus import verdict_table  # noqa: E402
from study_verify_rules import auc_cell  # noqa: E402

from ufm_coreg.eval.metrics import corner_error  # noqa: E402
from ufm_coreg.matching.content import (AGREE_PX, MIN_RESPONSE, MIN_WINDOWS, STEP, WINDOW,  # noqa: E402,F401
                                        local_shifts, warp_residual)
from ufm_coreg.matching.content import confirmed as aligned  # noqa: E402  (the audit's name for it)

FAR_PX, SUCCESS_PX = 5.0, 10.0


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return g.astype(np.float32)


def residual(image0, image1, H, mask0=None, mask1=None, **kw) -> dict:
    """What the warp ``H`` (image0 -> image1 pixels) leaves misaligned, on the images' grey levels
    as stored (:func:`ufm_coreg.matching.content.warp_residual`)."""
    return warp_residual(_gray(image0), _gray(image1), H, mask0, mask1, **kw)


def verdict(row: dict, min_windows: int = MIN_WINDOWS, agree: float = AGREE_PX, far: float = FAR_PX) -> str:
    """``gt-off``, ``gt-ok`` or ``undetermined`` from the GT's :func:`residual`."""
    if row["windows"] >= min_windows and row["residual_px"] is not None and row["residual_px"] > far:
        return "gt-off"
    return "gt-ok" if aligned(row, min_windows, agree) else "undetermined"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--categories", nargs="+", default=["Optical-Optical"])
    ap.add_argument("--seed", type=int, default=0, help="seed of the product regime's similarity")
    ap.add_argument("--limit", type=int, default=None, help="at most N pairs per category")
    ap.add_argument("--split", choices=("val", "train"), default="val",
                    help="SRIF split: the validation pairs 141-160 or the training pairs 1-140 (truth only)")
    ap.add_argument("--window", type=int, default=WINDOW)
    ap.add_argument("--step", type=int, default=STEP)
    ap.add_argument("--min-response", type=float, default=MIN_RESPONSE)
    ap.add_argument("--min-windows", type=int, default=MIN_WINDOWS)
    ap.add_argument("--agree", type=float, default=AGREE_PX)
    ap.add_argument("--far", type=float, default=FAR_PX)
    ap.add_argument("--score", default="", help="comma-separated matchers to score (corner error and residual)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.geo.homography import estimate_homography
    from ufm_coreg.eval.pairs import srif_product_pairs

    names = [n.strip() for n in args.score.split(",") if n.strip()]
    if names and args.split == "train":
        ap.error("--score is for the validation split; the training split is audited for its truth only")
    matchers = {n: build_matcher(n) for n in names}
    kw = dict(window=args.window, step=args.step, min_response=args.min_response)
    rows = []
    t0 = time.perf_counter()
    for spec in srif_product_pairs(categories=args.categories, limit=args.limit, seed=args.seed, split=args.split):
        p = spec.load()
        shape = p.image0.shape[:2]
        gt = residual(p.image0, p.image1, p.H_gt, p.mask0, p.mask1, **kw)
        row = {"category": spec.category, "pair": spec.id,
               "verdict": verdict(gt, args.min_windows, args.agree, args.far),
               "residual_px": {"gt": gt["residual_px"]}, "windows": {"gt": gt["windows"]}, "gt_error_px": {}}
        for n, m in matchers.items():
            r = m.match(p.image0, p.image1, tuple(p.modalities), p.mask0, p.mask1)
            H = estimate_homography(r.keypoints0, r.keypoints1, "magsac", 3.0)[0] if len(r) >= 4 else None
            row["gt_error_px"][n] = corner_error(H, p.H_gt, shape)
            res = residual(p.image0, p.image1, H, p.mask0, p.mask1, **kw)
            row["residual_px"][n], row["windows"][n] = res["residual_px"], res["windows"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    lines = [verdict_table(rows, ("gt-ok", "gt-off", "undetermined"), "gt-off pairs (GT residual, px)",
                           lambda r: f"{r['residual_px']['gt']:.1f}")]
    if names:
        lines += ["", "| category | warp | AUC@3/5/10, success: all pairs | pairs not gt-off | aligned by the images |",
                  "|---|---|---|---|---|"]
        for cat in dict.fromkeys(r["category"] for r in rows):
            rr = [r for r in rows if r["category"] == cat]
            keep = [r for r in rr if r["verdict"] != "gt-off"]
            for n in ["gt"] + names:
                meas = [r for r in rr if r["windows"][n] >= args.min_windows]
                ok = sum(aligned({"windows": r["windows"][n], "residual_px": r["residual_px"][n]},
                                 args.min_windows, args.agree) for r in meas)
                scores = (["–", "–"] if n == "gt" else
                          [auc_cell([r["gt_error_px"][n] for r in subset], SUCCESS_PX) for subset in (rr, keep)])
                lines.append(f"| {cat} | {n} | " + " | ".join(scores) + f" | {ok} of {len(meas)} |")
        lines.append(f"\n(success: corner error < {SUCCESS_PX:g} px against the GT; aligned by the images: ≥"
                     f" {args.min_windows} windows, median local shift ≤ {args.agree:g} px)")
    table = "\n".join(lines)
    print(table)
    print(f"{time.perf_counter() - t0:.0f} s, seed {args.seed}, scored {names}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "pairs": rows,
                                         "table": table}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
