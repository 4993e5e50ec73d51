"""How nodata margins move the UFM network: the same-grid validation pairs with image1 padded by
invalid pixels, matched with and without ``crop_to_valid``.

Each pair of the product-regime ``same-grid`` set (seed ``--seed``) is matched as it is and with
image1 inside a nodata frame (mask False, zeros): ``P`` px on the top and left (the content moves by
P), on the bottom and right (it does not move), or on every side; ``H_gt`` is moved with it, so a
matcher that ignores invalid pixels scores the same on every row. Matchers: ``ufm-net`` (the
network alone: refinement, no guided pass) and ``ufm`` (the shipped pair-level matcher), each with
the Matcher's default ``crop_to_valid`` and with it off.

    python experiments/study_nodata_margin.py --seed 0 --pads 32 64 --json OUT.json

prints one markdown table (corner error of the MAGSAC homography in px per pair and setting) and
a summary per setting (median corner error, success < 10 px). Reads the data folder only
(``UFM_COREG_DATA`` or ``../shared/data``); about 2 min on this project's 2-core machine.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ufm_coreg.eval.pairs import EvalPair, make_pair_set, translation  # noqa: E402

#: (label, (top, left, bottom, right) in units of the pad)
FRAMES = (("top-left", (1, 1, 0, 0)), ("bottom-right", (0, 0, 1, 1)), ("all sides", (1, 1, 1, 1)))


def framed(pair: EvalPair, top: int, left: int, bottom: int, right: int) -> EvalPair:
    """``pair`` with image1 inside a nodata frame: zeros, mask False; ``H_gt`` follows the content."""
    pad = ((top, bottom), (left, right))
    m1 = pair.mask1 if pair.mask1 is not None else np.ones(pair.image1.shape[:2], bool)
    return EvalPair(pair.set_name, pair.category, pair.id, pair.image0, np.pad(pair.image1, pad),
                    translation(left, top) @ pair.H_gt, pair.modalities, pair.mask0, np.pad(m1, pad), pair.meta)


def settings(pads) -> list[tuple[str, tuple[int, int, int, int]]]:
    out = [("as it is", (0, 0, 0, 0))]
    for p in pads:
        out += [(f"{p} px {name}", tuple(p * k for k in ks)) for name, ks in FRAMES]
    return out


def run(seed: int, pads, categories=None, limit=None) -> list[dict]:
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.eval.runner import match_pair, score_pair
    from ufm_coreg.matching.ufm import PRESETS

    matchers = {}
    for name in ("ufm-net", "ufm"):
        for crop in (True, False):
            matchers[f"{name}, crop {'on' if crop else 'off'}"] = build_matcher(
                name, ufm_options={"preset": dataclasses.replace(PRESETS["pair"], crop_to_valid=crop)})
    rows = []
    for spec in make_pair_set("same-grid", limit=limit, seed=seed, categories=categories):
        base = spec.load()
        for label, frame in settings(pads):
            pair = framed(base, *frame)
            for mname, m in matchers.items():
                res, secs, _ = match_pair(m, pair)
                row = score_pair(pair, res, secs)
                rows.append({"pair": spec.id, "category": spec.category, "frame": label, "matcher": mname,
                             "corner_error": float(row["corner_error"]), "n_matches": row["n_matches"],
                             "seconds": round(secs, 3)})
            print(f"{spec.id} {label}: " + ", ".join(f"{r['matcher']} {r['corner_error']:.1f}"
                                                    for r in rows[-len(matchers):]), file=sys.stderr)
    return rows


def summary(rows: list[dict]) -> str:
    """Markdown: one row per (matcher, frame) with the median corner error and the success rate."""
    keys = list(dict.fromkeys((r["matcher"], r["frame"]) for r in rows))
    lines = ["| matcher | image1 frame | pairs | median corner error px | success (< 10 px) |",
             "|---|---|---:|---:|---:|"]
    for m, f in keys:
        ce = np.array([r["corner_error"] for r in rows if r["matcher"] == m and r["frame"] == f])
        lines.append(f"| {m} | {f} | {len(ce)} | {np.median(ce):.1f} | {100 * np.mean(ce < 10):.0f}% |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pads", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--categories", nargs="*", default=None, help="same-grid categories (default: all)")
    ap.add_argument("--limit", type=int, default=None, help="at most N pairs a category")
    ap.add_argument("--json", default=None, help="write every row here")
    a = ap.parse_args(argv)
    if any(p < 1 for p in a.pads):
        print("study_nodata_margin: error: --pads must be >= 1 px", file=sys.stderr)
        return 2
    rows = run(a.seed, a.pads, a.categories, a.limit)
    print(summary(rows))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
