"""The UFM matcher with and without its hypothesis gate, and SIFT, on one pair set in one run.

Each pair is given to SIFT, to UFM without the gate (``hypothesis_gate=None``: the scale and
structural hypotheses run on every SAR pair) and to UFM as shipped (``hypothesis_gate=0.25``) in
turn, so that the three see the machine in the same state; per matcher the summary of
:func:`ufm_coreg.eval.runner.aggregate` and the median over pairs of UFM's time over SIFT's. The gate
only changes pairs with a SAR side (the hypotheses' scope): on the others the two UFM variants run
the same steps, so the ungated one is run on SAR pairs only and takes the gated row elsewhere.

    python experiments/study_hypothesis_gate.py --set scene-disjoint --limit 2 --json OUT.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from ufm_coreg.eval.matchers import build_matcher
from ufm_coreg.eval.pairs import make_pair_set
from ufm_coreg.eval.runner import aggregate, match_pair, score_pair
from ufm_coreg.matching.ufm import PRESETS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", default="scene-disjoint")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--categories", default=None, help="comma-separated categories to keep")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    cats = [c.strip() for c in a.categories.split(",")] if a.categories else None
    specs = make_pair_set(a.set, limit=a.limit, seed=a.seed, categories=cats)
    ungated = dataclasses.replace(PRESETS["pair"], hypothesis_gate=None)
    matchers = {"sift": build_matcher("sift"), "ufm-ungated": build_matcher("ufm", ufm_options={"preset": ungated}),
                "ufm": build_matcher("ufm")}
    rows = []
    for i, spec in enumerate(specs):
        pair = spec.load()
        for name, m in matchers.items():
            if name == "ufm-ungated" and "sar" not in pair.modalities:
                continue  # the same steps as the gated matcher (see the module doc)
            if i == 0:
                match_pair(m, pair)  # warm-up, untimed
            res, secs, _ = match_pair(m, pair)
            row = score_pair(pair, res, secs)
            row.update(matcher=name, hypothesis=res.extras.get("hypothesis"), gate=res.extras.get("hypothesis_gate"))
            rows.append(row)
            print(f"{name:12s} {pair.category}/{pair.id}: corner error {row['corner_error']:.2f} px, {secs:.2f} s",
                  flush=True)
    for r in [r for r in rows if r["matcher"] == "ufm"]:
        if not any(q["matcher"] == "ufm-ungated" and q["id"] == r["id"] and q["category"] == r["category"] for q in rows):
            rows.append(dict(r, matcher="ufm-ungated"))
    summary = {}
    for name in matchers:
        mine = [r for r in rows if r["matcher"] == name]
        summary[name] = {"overall": aggregate(mine)}
        for cat in dict.fromkeys(r["category"] for r in mine):
            summary[name][cat] = aggregate([r for r in mine if r["category"] == cat])
    t = {}
    for r in rows:
        t.setdefault((r["category"], r["id"]), {})[r["matcher"]] = r["time_s"]
    ratio = {name: float(np.median([v[name] / v["sift"] for v in t.values()])) for name in ("ufm-ungated", "ufm")}
    out = {"set": a.set, "limit": a.limit, "seed": a.seed, "pairs": rows, "summary": summary,
           "median_time_over_sift": ratio}
    with open(a.json, "w") as f:
        json.dump(out, f, indent=1, default=float)
    for name in matchers:
        s = summary[name]["overall"]
        print(f"{name:12s} AUC@3/5/10 {s['auc@3']:.1f} / {s['auc@5']:.1f} / {s['auc@10']:.1f}, success "
              f"{100 * s['success_rate']:.0f} %, median CE {s['median_corner_error']:.2f} px, "
              f"{s['time_per_pair_s']:.2f} s a pair (mean)")
    print("median over pairs of the time over SIFT's:", {k: round(v, 2) for k, v in ratio.items()})


if __name__ == "__main__":
    main()
