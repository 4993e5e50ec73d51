"""Where a pair's time goes in the UFM matcher's pair-level cascade, stage by stage, against SIFT.

Each pair of the set is given to SIFT and to the UFM matcher (one torch thread by default) in turn;
the matcher's stage methods are timed while it runs (inclusive seconds; a stage called inside
another is listed under its caller's path, e.g. ``scaled/guide``: the guided pass of a scale
hypothesis). The cascade's steps and their preset fields: docs/MODEL.md, "The matcher around the
network".

    python experiments/profile_pair_stages.py --set scene-disjoint --limit 1 --json OUT.json
    python experiments/profile_pair_stages.py --limit 1 --ufm-option box_search=false --json OUT.json
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import time

import numpy as np

from ufm_coreg.eval.matchers import build_matcher
from ufm_coreg.eval.pairs import make_pair_set
from ufm_coreg.eval.runner import match_pair, score_pair
from ufm_coreg.matching import guided as guided_mod
from ufm_coreg.matching.presets import split_options
from ufm_coreg.matching.ufm import Matcher

#: the timed stages: (object, attribute, name in the profile)
STAGES = [(Matcher, "_network", "network"), (Matcher, "_refine", "refine"), (Matcher, "_guide", "guide"),
          (Matcher, "_check", "recheck"), (Matcher, "_scaled", "scaled"), (Matcher, "_structural", "structural"),
          (Matcher, "_fine", "fine"), (Matcher, "_verify", "verify"),
          (guided_mod, "_match_resampled", "templates")]


class StageClock:
    """Inclusive seconds per call path of the wrapped stages (``install`` / ``uninstall``)."""

    def __init__(self):
        self.stack: list[str] = []
        self.times: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._saved = []

    def _wrap(self, fn, name):
        @functools.wraps(fn)
        def timed(*a, **kw):
            self.stack.append(name)
            path = "/".join(self.stack)
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.times[path] = self.times.get(path, 0.0) + time.perf_counter() - t0
                self.calls[path] = self.calls.get(path, 0) + 1
                self.stack.pop()
        return timed

    @contextlib.contextmanager
    def installed(self):
        for owner, attr, name in STAGES:
            fn = getattr(owner, attr)
            self._saved.append((owner, attr, fn))
            setattr(owner, attr, self._wrap(fn, name))
        try:
            yield self
        finally:
            for owner, attr, fn in reversed(self._saved):
                setattr(owner, attr, fn)
            self._saved.clear()

    def take(self) -> dict:
        out = {k: {"s": round(v, 3), "calls": self.calls[k]} for k, v in sorted(self.times.items())}
        self.times, self.calls = {}, {}
        return out


def _option(text: str):
    """``KEY=VAL`` -> (key, value): ``none``/``never`` None, ``true``/``false`` a bool, numbers numbers."""
    key, _, val = text.partition("=")
    if val.strip().lower() in ("none", "never", "true", "false"):
        return key, {"true": True, "false": False}.get(val.strip().lower())
    for cast in (int, float):
        try:
            return key, cast(val)
        except ValueError:
            pass
    return key, val


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", default="scene-disjoint")
    ap.add_argument("--limit", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--categories", default=None, help="comma-separated categories to keep")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ufm-option", action="append", default=[], help="KEY=VAL, a matcher option or preset field")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    cats = [c.strip() for c in a.categories.split(",")] if a.categories else None
    specs = make_pair_set(a.set, limit=a.limit, seed=a.seed, categories=cats)
    opts = split_options(dict([_option(o) for o in a.ufm_option], threads=a.threads))
    sift, ufm = build_matcher("sift"), build_matcher("ufm", ufm_options=opts)
    clock = StageClock()
    rows = []
    for i, spec in enumerate(specs):
        pair = spec.load()
        if i == 0:
            match_pair(ufm, pair)  # warm-up, untimed
        _, t_sift, _ = match_pair(sift, pair)
        with clock.installed():
            res, t_ufm, _ = match_pair(ufm, pair)
        row = score_pair(pair, res, t_ufm)
        ex = res.extras
        row.update(sift_s=t_sift, ratio=t_ufm / max(t_sift, 1e-9), size=[list(pair.image0.shape[:2]),
                   list(pair.image1.shape[:2])], stages=clock.take(), hypothesis=ex.get("hypothesis"),
                   gate=ex.get("hypothesis_gate"), recheck=ex.get("recheck"), guided=ex.get("guided"),
                   fine_step=ex.get("fine_step"))
        rows.append(row)
        top = {k: v["s"] for k, v in row["stages"].items() if "/" not in k}
        print(f"{pair.category}/{pair.id} {row['size']}: ufm {t_ufm:.2f} s, sift {t_sift:.2f} s "
              f"({row['ratio']:.1f}x), CE {row['corner_error']:.2f}; {top}", flush=True)
    with open(a.json, "w") as f:
        json.dump({"set": a.set, "limit": a.limit, "options": a.ufm_option, "pairs": rows,
                   "median_ratio": float(np.median([r["ratio"] for r in rows]))}, f, indent=1, default=str)
    print("median UFM / SIFT:", round(float(np.median([r["ratio"] for r in rows])), 2))


if __name__ == "__main__":
    main()
