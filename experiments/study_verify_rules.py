"""Which of a pair's matches should the UFM matcher return? Output rules compared on the same matches.

The matcher runs once per pair without its last steps (``verify_px=None, structural_hypothesis=None,
fine_template=None``: session 9's output); each rule then keeps a subset of those matches, and the evaluation's fit
(MAGSAC++ homography at 3 px) scores what is kept: homography AUC@3/5/10 and success (< 10 px) per
category, pooled over the seeds of the synthetic warps. Rules:

- ``none``: every match;
- ``conf>qXX``: confidence at or above the XX-th percentile of the pair's;
- ``within D``: within D px of the pair's own MAGSAC++ homography at 3 px
  (:func:`ufm_coreg.matching.guided.verify_mask`; ``within 2.0`` is the shipped ``verify_px``);
- ``magsac T``: the inliers of MAGSAC++ at T px;
- ``local D``: residual to the 3-px homography within D px of the median residual of the 8 nearest
  matches (a local-consistency rule).

    python experiments/study_verify_rules.py --set same-grid --seeds 0 1 2 3 4
    python experiments/study_verify_rules.py --set srif-product --seeds 0 1

Prints a markdown table (rule × category). Reads the data folder only (``UFM_COREG_DATA`` or
``../shared/data``). About 1 min for the same-grid set over five seeds, 9 min for the SRIF product
regime over two, on this project's 2-core machine.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ufm_coreg.eval import metrics as M  # noqa: E402
from ufm_coreg.matching.base import MatchResult  # noqa: E402
from ufm_coreg.matching.guided import verify_mask  # noqa: E402


def _everything(res: MatchResult) -> np.ndarray:
    return np.ones(len(res), bool)


def confidence_rule(q: float):
    def keep(res: MatchResult) -> np.ndarray:
        return res.confidence >= np.quantile(res.confidence, q) if len(res) else _everything(res)
    return keep


def within_rule(d: float):
    def keep(res: MatchResult) -> np.ndarray:
        mask = verify_mask(res, d)
        return _everything(res) if mask is None else mask
    return keep


def magsac_rule(t: float, min_keep: int = 8):
    def keep(res: MatchResult) -> np.ndarray:
        if len(res) < max(4, min_keep):
            return _everything(res)
        H, inl = M.estimate_homography(res.keypoints0, res.keypoints1, "magsac", t)
        return inl if H is not None and inl.sum() >= min_keep else _everything(res)
    return keep


def local_rule(d: float, k: int = 8, min_keep: int = 8):
    def keep(res: MatchResult) -> np.ndarray:
        if len(res) < k + 2:
            return _everything(res)
        H, _ = M.estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)
        if H is None:
            return _everything(res)
        r = M.apply_homography(H, res.keypoints0) - res.keypoints1
        D = np.linalg.norm(res.keypoints1[:, None] - res.keypoints1[None], axis=2)
        np.fill_diagonal(D, np.inf)
        med = np.median(r[np.argsort(D, axis=1)[:, :k]], axis=1)
        out = np.linalg.norm(r - med, axis=1) < d
        return out if out.sum() >= min_keep else _everything(res)
    return keep


RULES = {
    "none": lambda res: _everything(res),
    "conf>q25": confidence_rule(0.25), "conf>q50": confidence_rule(0.50),
    "within 1.0": within_rule(1.0), "within 1.5": within_rule(1.5), "within 2.0": within_rule(2.0),
    "within 2.5": within_rule(2.5),
    "magsac 2.0": magsac_rule(2.0), "magsac 1.5": magsac_rule(1.5),
    "local 1.0": local_rule(1.0), "local 2.0": local_rule(2.0),
}


def corner_error(res: MatchResult, H_gt: np.ndarray, shape0) -> float:
    """The evaluation's corner error (``ufm-coreg evaluate``: MAGSAC++ homography at 3 px; inf
    without one)."""
    return M.corner_error(M.estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)[0], H_gt, shape0)


def score(pairs, rules=RULES) -> dict:
    """``pairs``: (category, MatchResult, H_gt, shape0) tuples -> {rule: {category: [corner errors]}}
    (Optical-SAR, whose SRIF truth is unusable, is left out of ``overall``)."""
    out: dict = {name: defaultdict(list) for name in rules}
    for cat, res, H_gt, shape0 in pairs:
        for name, rule in rules.items():
            ce = corner_error(res.subset(rule(res)), H_gt, shape0)
            out[name][cat].append(ce)
            if cat != "Optical-SAR":
                out[name]["overall"].append(ce)
    return out


def auc_cell(errors, success_px: float = 10.0) -> str:
    """Corner errors -> "AUC@3 / 5 / 10, success %" (success: below ``success_px``); "–" when empty."""
    e = np.asarray(list(errors), float)
    if not len(e):
        return "–"
    a = M.homography_auc(e, (3, 5, 10))
    return f"{a[0]:.1f} / {a[1]:.1f} / {a[2]:.1f}, {100 * np.mean(e < success_px):.0f} %"


def markdown(scores: dict) -> str:
    cats = sorted({c for per in scores.values() for c in per}, key=lambda c: (c == "overall", c))
    lines = ["| rule | " + " | ".join(cats) + " |", "|---|" + "---|" * len(cats)]
    for name, per in scores.items():
        lines.append(f"| {name} | " + " | ".join(auc_cell(per.get(c, [])) for c in cats) + " |")
    return "\n".join(lines)


def study_parser(doc: str, json_help: str) -> argparse.ArgumentParser:
    """The options of a study on the validation pairs (this one and ``study_fine_pass.py``): the set,
    the seeds of its synthetic warps, a limit of pairs a category and a JSON output."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--set", default="same-grid", choices=("same-grid", "srif-product"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--limit", type=int, help="at most this many pairs a category")
    ap.add_argument("--json", type=Path, help=json_help)
    return ap


def main(argv=None) -> int:
    args = study_parser(__doc__, "write the corner errors per rule and category here").parse_args(argv)
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.eval.pairs import make_pair_set
    from ufm_coreg.matching.ufm import PRESETS

    preset = dataclasses.replace(PRESETS["pair"], verify_px=None, structural_hypothesis=None, fine_template=None)
    matcher = build_matcher("ufm", ufm_options={"preset": preset})
    pairs = []
    for seed in args.seeds:
        for spec in make_pair_set(args.set, limit=args.limit, seed=seed):
            p = spec.load()
            res = matcher.match(p.image0, p.image1, tuple(p.modalities), p.mask0, p.mask1)
            pairs.append((p.category, res, p.H_gt, p.image0.shape[:2]))
    scores = score(pairs)
    print(f"{args.set}, seeds {args.seeds}: AUC@3 / 5 / 10 and success, {len(pairs)} pairs\n")
    print(markdown(scores))
    if args.json:
        args.json.write_text(json.dumps({k: dict(v) for k, v in scores.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
