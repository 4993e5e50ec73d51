"""Sentinel-1 ↔ Sentinel-2 validation crops moved further than the validation set moves them.

The same-grid S1↔S2 validation pairs (``ufm-coreg evaluate --set same-grid``) carry a random
homography with at most 15 px of shift; the issue's product regime allows 30 px. This benchmark
translates each crop's reference by a further ``--shift`` px in a random direction (seeded per pair)
and scores the UFM matcher exactly as ``ufm-coreg evaluate`` does (MAGSAC++ homography at 3 px,
corner error, AUC@3/5/10, success < 10 px), pooled over ``--seeds``; the overlap shrinks with the
shift, as it does for real input.

    python benchmarks/bench_s1s2_shift.py --shift 24 --seeds 0 1 2 3 4
    python benchmarks/bench_s1s2_shift.py --shift 24 --matcher-option structural_hypothesis=none

Prints one line per configuration (``--matcher-option KEY=VAL``: an option of the UFM matcher or a
field of its pair preset, ``ufm_coreg.matching.presets.MatcherPreset``); ``--json`` writes the
corner errors. Reads the data folder only
(``UFM_COREG_DATA`` or ``../shared/data``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CATEGORY = "SAR-Optical (S1 VV / S2 red)"


def shifted(pair, shift: float, rng: np.random.Generator):
    """``(image1', valid1', H_gt')``: ``pair``'s reference translated by ``shift`` px in a direction
    drawn from ``rng``; ``H_gt' = T·H_gt``."""
    from ufm_coreg.eval.pairs import translation, warp_with_homography

    a = rng.uniform(0.0, 2 * np.pi)
    T = translation(shift * np.cos(a), shift * np.sin(a))
    img1, v1 = warp_with_homography(pair.image1, np.linalg.inv(T), pair.image1.shape[:2], src_valid=pair.mask1)
    return img1, v1, T @ pair.H_gt


def run(matcher, shift: float, seeds) -> tuple[list[float], float]:
    """Corner errors (px) of ``matcher`` on every S1↔S2 validation crop of every seed, moved by
    ``shift`` px, scored by the evaluation's own :func:`~ufm_coreg.eval.runner.score_pair`, and the
    mean seconds a pair."""
    from dataclasses import replace

    from ufm_coreg.eval.pairs import make_pair_set
    from ufm_coreg.eval.runner import score_pair

    errors, seconds = [], 0.0
    for seed in seeds:
        rng = np.random.default_rng([100, int(seed)])
        for spec in make_pair_set("same-grid", seed=int(seed), categories=[CATEGORY]):
            p = spec.load()
            img1, v1, H = shifted(p, shift, rng)
            moved = replace(p, image1=img1, mask1=v1, H_gt=H)
            t = time.perf_counter()
            r = matcher.match(moved.image0, moved.image1, tuple(moved.modalities), moved.mask0, moved.mask1)
            sec = time.perf_counter() - t
            seconds += sec
            errors.append(score_pair(moved, r, sec)["corner_error"])
    return errors, seconds / max(1, len(errors))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shift", type=float, default=24.0, help="further translation of the reference (px)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--matcher-option", action="append", default=[], metavar="KEY=VAL",
                    help="UFM matcher option or field of its pair preset (repeatable), e.g. "
                         "structural_hypothesis=none")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from ufm_coreg.cli.options import parse_matcher_options
    from ufm_coreg.eval import metrics as M
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.matching.presets import split_options

    opts = parse_matcher_options(args.matcher_option, "--matcher-option")
    errors, sec = run(build_matcher("ufm", ufm_options=split_options(opts)), args.shift, args.seeds)
    auc = M.homography_auc(errors, (3, 5, 10))
    e = np.asarray(errors)
    print(f"S1<->S2 moved {args.shift:g} px further, options {opts or 'default'}, seeds {args.seeds}: "
          f"AUC@3/5/10 {auc[0]:.1f} / {auc[1]:.1f} / {auc[2]:.1f}, success {100 * np.mean(e < 10):.0f} % "
          f"of {len(e)} pairs, {sec:.2f} s a pair")
    if args.json:
        args.json.write_text(json.dumps({"shift": args.shift, "options": opts, "seeds": args.seeds,
                                         "corner_errors": errors, "auc": auc, "seconds_per_pair": sec}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
