"""The UFM matcher's `pair` preset against the same cascade without its speed settings, and SIFT, in one run.

Each pair is given to SIFT, to UFM without the preset's speed settings (``before``:
``box_search=False``, ``guided_settle=None``, ``fine_settle_px=None``: the per-template FFT search
and every guided and fine pass) and to UFM with the shipped `pair` preset (``after``) in turn, one
torch thread each by default, so that the three see the machine in the same state. Per matcher the
summary of :func:`ufm_coreg.eval.runner.aggregate` overall and per category, and the median over
pairs of each UFM variant's time over SIFT's. ``--variant NAME:KEY=VAL,...`` adds a variant (preset
fields of `pair`, e.g. ``--variant no-settle:guided_settle=none,fine_settle_px=none``).

    python experiments/study_pair_speed.py --set scene-disjoint --limit 2 --json OUT.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import numpy as np

from ufm_coreg.eval.matchers import build_matcher
from ufm_coreg.eval.pairs import make_pair_set
from ufm_coreg.eval.runner import aggregate, match_pair, score_pair
from ufm_coreg.matching.presets import PRESETS

#: the `pair` preset's speed settings switched off: the cascade's passes as they run without them
BEFORE = {"box_search": False, "guided_settle": None, "fine_settle_px": None}


def _variant(text: str) -> tuple[str, dict]:
    """``NAME:KEY=VAL,KEY=VAL`` -> (name, preset fields); ``none`` is None, numbers are numbers."""
    name, _, rest = text.partition(":")
    fields = {}
    for item in filter(None, rest.split(",")):
        key, _, val = item.partition("=")
        val = val.strip()
        if val.lower() in ("none", "never"):
            fields[key.strip()] = None
        elif val.lower() in ("true", "false"):
            fields[key.strip()] = val.lower() == "true"
        else:
            fields[key.strip()] = float(val) if "." in val else int(val)
    return name.strip(), fields


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", default="scene-disjoint")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--categories", default=None, help="comma-separated categories to keep")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of UFM (default 1)")
    ap.add_argument("--variant", action="append", default=[], help="NAME:KEY=VAL,... preset fields of `pair`")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    cats = [c.strip() for c in a.categories.split(",")] if a.categories else None
    specs = make_pair_set(a.set, limit=a.limit, seed=a.seed, categories=cats)
    variants = {"before": BEFORE, **dict(_variant(v) for v in a.variant), "after": {}}
    matchers = {"sift": build_matcher("sift")}
    for name, fields in variants.items():
        preset = dataclasses.replace(PRESETS["pair"], **fields)
        matchers[name] = build_matcher("ufm", ufm_options={"preset": preset, "threads": a.threads})
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = []
    for i, spec in enumerate(specs):
        pair = spec.load()
        for name, m in matchers.items():
            if i == 0:
                match_pair(m, pair)  # warm-up, untimed
            res, secs, _ = match_pair(m, pair)
            row = score_pair(pair, res, secs)
            ex = res.extras
            row.update(matcher=name, hypothesis=ex.get("hypothesis"), gate=ex.get("hypothesis_gate"),
                       settled=ex.get("guided_settled"), fine_passes=ex.get("fine_passes"))
            rows.append(row)
            print(f"{name:10s} {pair.category}/{pair.id}: corner error {row['corner_error']:.2f} px, {secs:.2f} s",
                  flush=True)
    summary = {}
    for name in matchers:
        mine = [r for r in rows if r["matcher"] == name]
        summary[name] = {"overall": aggregate(mine)}
        for cat in dict.fromkeys(r["category"] for r in mine):
            summary[name][cat] = aggregate([r for r in mine if r["category"] == cat])
    t = {}
    for r in rows:
        t.setdefault((r["category"], r["id"]), {})[r["matcher"]] = r["time_s"]
    ratio = {name: float(np.median([v[name] / v["sift"] for v in t.values()])) for name in variants}
    out = {"set": a.set, "limit": a.limit, "seed": a.seed, "threads": a.threads, "variants": variants,
           "started": started, "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "load_average": os.getloadavg(), "pairs": rows, "summary": summary, "median_time_over_sift": ratio,
           "median_sift_s": float(np.median([v["sift"] for v in t.values()]))}
    with open(a.json, "w") as f:
        json.dump(out, f, indent=1, default=float)
    for name in matchers:
        s = summary[name]["overall"]
        print(f"{name:10s} AUC@3/5/10 {s['auc@3']:.1f} / {s['auc@5']:.1f} / {s['auc@10']:.1f}, success "
              f"{100 * s['success_rate']:.0f} %, median CE {s['median_corner_error']:.2f} px, "
              f"{s['time_per_pair_s']:.2f} s a pair (mean)")
    print("median over pairs of the time over SIFT's:", {k: round(v, 2) for k, v in ratio.items()})


if __name__ == "__main__":
    main()
