"""The UFM matcher's fine pass: its settings compared on the same matches.

The matcher runs once per pair without the fine pass (``fine_template=None``: session 10's output,
verified, with the structural hypothesis on SAR pairs); each variant then runs
:func:`ufm_coreg.matching.guided.fine_rematch` on that result with its own templates, lattice step,
search radius, passes, whether the pair's matches are kept (``+``) or replaced (``only``) and, in
one, a cap on the templates a pass (large images get a coarser lattice), and the
evaluation's fit (MAGSAC++ homography at 3 px) scores it: homography AUC@3/5/10 and success (< 10 px)
per category, pooled over the seeds of the synthetic warps, and the variant's seconds a pair. A
variant is named ``template/step/±radius ×passes``; ``32/8/±4 ×2 +`` is the shipped default.

    python experiments/study_fine_pass.py --set same-grid --seeds 0 1 2 3 4
    python experiments/study_fine_pass.py --set srif-product --seeds 0

Prints a markdown table (variant × category, then seconds a pair). Reads the data folder only
(``UFM_COREG_DATA`` or ``../shared/data``). About 8 min for the same-grid set over five seeds and 15
min for the SRIF product regime over one on this project's 2-core machine.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from study_verify_rules import corner_error, markdown, study_parser  # noqa: E402

from ufm_coreg.matching.base import drop_invalid  # noqa: E402
from ufm_coreg.matching.guided import (FINE_ITERATIONS, FINE_RADIUS, FINE_STEP, FINE_TEMPLATE,  # noqa: E402
                                       fine_rematch)

#: name -> fine_rematch keywords (None: the input as it is)
VARIANTS = {
    "none (session 10)": None,
    "32/16/±3 ×1 +": dict(step=16, search_radius=3, iterations=1),
    "32/8/±3 ×1 +": dict(search_radius=3, iterations=1),
    "24/8/±3 ×1 +": dict(template_size=24, search_radius=3, iterations=1),
    "48/8/±3 ×1 +": dict(template_size=48, search_radius=3, iterations=1),
    "32/8/±4 ×1 +": dict(search_radius=4, iterations=1),
    "32/8/±3 ×1 only": dict(search_radius=3, iterations=1, keep_input=False),
    "32/8/±3 ×2 +": dict(search_radius=3, iterations=2),
    "32/8/±3 ×3 +": dict(search_radius=3, iterations=3),
    f"{FINE_TEMPLATE}/{FINE_STEP}/±{FINE_RADIUS} ×{FINE_ITERATIONS} + (shipped)": {},
    "32/8/±5 ×2 +": dict(search_radius=5, iterations=2),
    "32/8/±4 ×2 +, ≤ 4096 templates": dict(search_radius=4, iterations=2, max_templates=4096),
}


def run_variants(pair, res, variants=VARIANTS) -> tuple[dict, dict]:
    """Corner error and seconds of every variant on one loaded pair and its pre-fine result."""
    from ufm_coreg.matching.ufm import prepare_image

    v0 = prepare_image(pair.image0, pair.modalities[0], pair.mask0, None).valid
    v1 = prepare_image(pair.image1, pair.modalities[1], pair.mask1, None).valid
    errors, seconds = {}, {}
    for name, kw in variants.items():
        t0 = time.perf_counter()
        out = res
        if kw is not None:  # as the matcher does: the fine set's matches on invalid pixels dropped
            out, info = fine_rematch(pair.image0, pair.image1, pair.modalities, v0, v1, res, **kw)
            out = drop_invalid(out, v0, v1) if info["fine"] else out
        seconds[name] = time.perf_counter() - t0
        errors[name] = corner_error(out, pair.H_gt, pair.image0.shape[:2])
    return errors, seconds


def main(argv=None) -> int:
    args = study_parser(__doc__, "write the corner errors and seconds per variant and category here").parse_args(argv)
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.eval.pairs import make_pair_set
    from ufm_coreg.matching.ufm import PRESETS

    matcher = build_matcher("ufm", ufm_options={"preset": dataclasses.replace(PRESETS["pair"], fine_template=None)})
    scores: dict = {name: defaultdict(list) for name in VARIANTS}
    secs: dict = {name: [] for name in VARIANTS}
    n = 0
    for seed in args.seeds:
        for spec in make_pair_set(args.set, limit=args.limit, seed=seed):
            p = spec.load()
            res = matcher.match(p.image0, p.image1, tuple(p.modalities), p.mask0, p.mask1)
            errors, seconds = run_variants(p, res)
            n += 1
            for name in VARIANTS:
                scores[name][p.category].append(errors[name])
                secs[name].append(seconds[name])
                if p.category != "Optical-SAR":  # SRIF's Optical-SAR truth is unusable (docs/MODEL.md)
                    scores[name]["overall"].append(errors[name])
    print(f"{args.set}, seeds {args.seeds}: AUC@3 / 5 / 10 and success, {n} pairs\n")
    print(markdown(scores).replace("| rule |", "| variant |", 1))
    print("\nseconds a pair (the fine pass alone): "
          + "; ".join(f"{k} {np.mean(v):.2f}" for k, v in secs.items()))
    if args.json:
        args.json.write_text(json.dumps({"errors": {k: dict(v) for k, v in scores.items()}, "seconds": secs},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
