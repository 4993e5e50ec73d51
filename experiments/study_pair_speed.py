"""The UFM matcher's `pair` preset against variants of its speed settings, and SIFT, in one run.

Each pair is given to SIFT, to UFM without the preset's speed settings (``before``:
``box_search=False``, ``guided_settle=None``, ``fine_settle_px=None``: the per-template FFT search
and every guided and fine pass; ``--no-before`` leaves it out), to each ``--variant`` and to UFM
with the shipped `pair` preset (``after``) in turn, one torch thread each by default, so that all
see the machine in the same state. Per matcher the summary of
:func:`ufm_coreg.eval.runner.aggregate` overall and per category, and the median over pairs of each
UFM variant's time over SIFT's, and of its CPU time (``time.process_time``; on a loaded machine
the measure of a variant's own cost) over SIFT's and over the shipped preset's. ``--skip N`` leaves
out the first N pairs of each category (``--skip 2 --limit 3``: the third to fifth).

``--variant NAME:KEY=VAL,...`` adds a variant. A key is a preset field of `pair` (e.g.
``--variant no-settle:guided_settle=none,fine_settle_px=none``, ``--variant r512:recheck_sides=512``;
several sides as ``recheck_sides=512+224``), an option of the matcher's constructor
(:data:`MATCHER_OPTIONS`: ``max_matches=500``, ``max_side=320``) or one of the study's own rules,
which the matcher does not have and the script patches into that variant's matcher only
(:data:`STUDY_RULES`):

- ``guided_radius1`` / ``guided_radius2``: the search radius (px) of the first / the later passes of
  each guided re-matching (the matcher's is 8 px for every pass);
- ``radius1_support``: the first pass uses ``guided_radius1`` only when at least this fraction of
  the set it re-matches agrees with one MAGSAC++ homography at 3 px (else 8 px);
- ``recheck_gate``: a one-modality pair whose first set the recheck does not confirm is still not
  rechecked when its guided lattice agrees with one homography at 3 px on at least this fraction
  of the templates (counted as the hypothesis gate counts);
- ``recheck_structural=false``: the recheck runs the scale hypotheses only, not the structural one.

    python experiments/study_pair_speed.py --set scene-disjoint --limit 2 --json OUT.json
    python experiments/study_pair_speed.py --set scene-disjoint --limit 1 --no-before \\
        --variant mm500:max_matches=500 --variant r2:guided_radius2=4 --json OUT.json
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import time
import types

import numpy as np

from ufm_coreg.eval.matchers import build_matcher
from ufm_coreg.eval.pairs import make_pair_set
from ufm_coreg.eval.runner import aggregate, match_pair, score_pair
from ufm_coreg.matching import guided as guided_mod
from ufm_coreg.matching.presets import PRESET_FIELDS, PRESETS
from ufm_coreg.matching.ufm import RADAR, Matcher

#: the `pair` preset's speed settings switched off: the cascade's passes as they run without them
BEFORE = {"box_search": False, "guided_settle": None, "fine_settle_px": None}
#: options of the matcher's constructor a variant may set (the rest of a variant's keys are preset
#: fields or study rules)
MATCHER_OPTIONS = ("max_matches", "max_side", "threshold")
#: the study's own rules (module doc), patched into a variant's matcher
STUDY_RULES = ("guided_radius1", "guided_radius2", "radius1_support", "recheck_gate", "recheck_structural")
#: the guided pass's search radius in the matcher (guided_rematch's default)
GUIDED_RADIUS = inspect.signature(guided_mod.guided_rematch).parameters["search_radius"].default


def _value(val: str):
    """One value of a variant: ``none``/``never`` None, ``true``/``false`` a bool, ``a+b`` a tuple,
    numbers numbers."""
    val = val.strip()
    if val.lower() in ("none", "never"):
        return None
    if val.lower() in ("true", "false"):
        return val.lower() == "true"
    if "+" in val:
        return tuple(_value(v) for v in val.split("+"))
    try:
        return float(val) if "." in val else int(val)
    except ValueError:
        return val


def _variant(text: str) -> tuple[str, dict]:
    """``NAME:KEY=VAL,KEY=VAL`` -> (name, fields); ``none`` is None, numbers are numbers."""
    name, _, rest = text.partition(":")
    fields = {}
    for item in filter(None, rest.split(",")):
        key, _, val = item.partition("=")
        fields[key.strip()] = _value(val)
    return name.strip(), fields


def split_variant(fields: dict) -> tuple[dict, dict, dict]:
    """A variant's fields -> (preset fields, matcher options, study rules); an unknown key is a
    ValueError naming it."""
    unknown = [k for k in fields if k not in PRESET_FIELDS + MATCHER_OPTIONS + STUDY_RULES]
    if unknown:
        raise ValueError(f"unknown variant key(s) {', '.join(unknown)}: use preset fields, "
                         f"{', '.join(MATCHER_OPTIONS)} or {', '.join(STUDY_RULES)}")
    pick = lambda names: {k: v for k, v in fields.items() if k in names}  # noqa: E731
    return pick(PRESET_FIELDS), pick(MATCHER_OPTIONS), pick(STUDY_RULES)


# ------------------------------------------------------------------ the study's rules (monkeypatches)
#: the radii of the guided re-matching that is running, and the pass it is at (None: the matcher's)
_RADII: dict = {"radii": None, "pass": 0}
_match_resampled = guided_mod._match_resampled


def _match_resampled_radii(sm, *args, **kw):
    """guided's ``_match_resampled`` with the pass's radius of :data:`_RADII` (the fine pass and
    matchers without the rules: unchanged)."""
    radii = _RADII["radii"]
    if radii is not None:
        r = radii[min(_RADII["pass"], 1)]
        _RADII["pass"] += 1
        if r != sm.search_radius:
            sm = _with_radius(sm, r)
    return _match_resampled(sm, *args, **kw)


def _with_radius(sm, r: int):
    """A copy of the structural matcher ``sm`` searching ± ``r`` px."""
    clone = object.__new__(type(sm))
    clone.__dict__.update(sm.__dict__, search_radius=int(r))
    return clone


def _support_fraction(res) -> float:
    """The fraction of a set's matches on one MAGSAC++ homography at 3 px (0 for fewer than 4)."""
    if len(res) < 4:
        return 0.0
    _, inl = guided_mod.fit_homography(res.keypoints0, res.keypoints1, 3.0)
    return float(inl.sum()) / len(res)


def apply_rules(matcher: Matcher, rules: dict) -> Matcher:
    """Patch the study's rules (module doc) into one matcher instance; returns it."""
    if not rules:
        return matcher
    r1 = int(rules.get("guided_radius1", GUIDED_RADIUS))
    r2 = int(rules.get("guided_radius2", GUIDED_RADIUS))
    need = rules.get("radius1_support")
    if (r1, r2) != (GUIDED_RADIUS, GUIDED_RADIUS):
        guided_mod._match_resampled = _match_resampled_radii

        def _guide(self, images, mods, prepared, res):
            support = _support_fraction(res) if need is not None else None
            first = r1 if need is None or support >= float(need) else GUIDED_RADIUS
            _RADII.update(radii=(first, r2), **{"pass": 0})
            try:
                out = Matcher._guide(self, images, mods, prepared, res)
            finally:
                _RADII.update(radii=None, **{"pass": 0})
            out.extras.setdefault("study_radius1", first)
            out.extras.setdefault("study_support1", support)
            return out

        matcher._guide = types.MethodType(_guide, matcher)
    gate = rules.get("recheck_gate")
    if gate is not None:
        def _check(self, images, mods, prepared, res):
            c = Matcher._check(self, images, mods, prepared, res)
            if c is not None and not c["confirmed"]:
                agree = res.extras.get("guided_agree")
                lattice = max(1.0, float(prepared[1].valid.sum()) / float(self.preset.guided_step) ** 2)
                fraction = 0.0 if agree is None else float(agree) / lattice
                if fraction >= float(gate):  # the recheck's hypotheses skipped: counted as confirmed
                    c = dict(c, confirmed=True, study_gated=round(fraction, 4))
            return c

        matcher._check = types.MethodType(_check, matcher)
    if rules.get("recheck_structural") is False:
        def _structural(self, images, mods, prepared, original):
            if not self._runs(self.preset.structural_hypothesis, mods) or not any(m in RADAR for m in mods):
                from ufm_coreg.matching.base import MatchResult

                return MatchResult.empty(reason="study: no structural set on a recheck")
            return Matcher._structural(self, images, mods, prepared, original)

        matcher._structural = types.MethodType(_structural, matcher)
    return matcher


def build_variant(fields: dict, threads: int) -> Matcher:
    """The UFM matcher of one variant: the `pair` preset with its preset fields, its matcher
    options and the study's rules."""
    preset_fields, options, rules = split_variant(fields)
    preset = dataclasses.replace(PRESETS["pair"], **preset_fields)
    return apply_rules(build_matcher("ufm", ufm_options={"preset": preset, "threads": threads, **options}), rules)


def skip_first(specs: list, skip: int) -> list:
    """``specs`` without the first ``skip`` of each category (in the set's order)."""
    seen: dict = {}
    out = []
    for spec in specs:
        seen[spec.category] = seen.get(spec.category, 0) + 1
        if seen[spec.category] > skip:
            out.append(spec)
    return out


# ------------------------------------------------------------------ summaries
def summarise(rows: list[dict], names) -> tuple[dict, dict]:
    """(per matcher: aggregate overall and per category, per UFM variant: the median over pairs of
    its time over SIFT's)."""
    summary = {}
    for name in names:
        mine = [r for r in rows if r["matcher"] == name]
        summary[name] = {"overall": aggregate(mine)}
        for cat in dict.fromkeys(r["category"] for r in mine):
            summary[name][cat] = aggregate([r for r in mine if r["category"] == cat])
    ratio = {name: _median_ratio(rows, name, "time_s") for name in names if name != "sift"}
    return summary, ratio


def _median_ratio(rows: list[dict], name: str, key: str, over: str = "sift") -> float:
    """The median over pairs of matcher ``name``'s ``key`` (seconds) over matcher ``over``'s."""
    t = {}
    for r in rows:
        t.setdefault((r["category"], r["id"]), {})[r["matcher"]] = r.get(key)
    return float(np.median([v[name] / max(v[over], 1e-9) for v in t.values()]))


def _cell(s: dict) -> str:
    return (f"{s['auc@3']:.1f} / {s['auc@5']:.1f} / {s['auc@10']:.1f}, {100 * s['success_rate']:.0f} %, "
            f"{s['median_corner_error']:.2f}, {s['time_per_pair_s']:.1f}")


def markdown(out: dict) -> str:
    """The run as markdown: per category and overall (AUC@3 / 5 / 10, success, median corner error,
    mean s/pair) per matcher, the median time over SIFT's, and each pair's corner error and ratio."""
    names = [n for n in out["summary"] if n != "sift"]
    summary, ratio = out["summary"], out["median_time_over_sift"]
    cats = [c for c in summary["sift"] if c != "overall"] + ["overall"]
    lines = ["| category (pairs) | " + " | ".join(names) + " | SIFT s/pair |",
             "|---|" + "---|" * len(names) + "---:|"]
    for c in cats:
        label = f"**{c}**" if c == "overall" else c
        lines.append(f"| {label} ({summary['sift'][c]['n_pairs']}) | "
                     + " | ".join(_cell(summary[n][c]) for n in names)
                     + f" | {summary['sift'][c]['time_per_pair_s']:.2f} |")
    lines.append("| **median over pairs of the time / SIFT's** | " + " | ".join(f"{ratio[n]:.2f}×" for n in names)
                 + f" | 1× (median {out['median_sift_s']:.2f} s) |")
    if "median_cpu_over_after" in out:
        lines.append("| median over pairs of the CPU time / SIFT's | "
                     + " | ".join(f"{out['median_cpu_over_sift'][n]:.2f}×" for n in names) + " | 1× |")
        lines.append("| median over pairs of the CPU time / `after`'s | "
                     + " | ".join(f"{out['median_cpu_over_after'][n]:.2f}" for n in names) + " | |")
    pairs = {}
    for r in out["pairs"]:
        pairs.setdefault((r["category"], r["id"]), {})[r["matcher"]] = r
    lines += ["", "| pair | SIFT s | " + " | ".join(f"{n} CE px, × SIFT" for n in names) + " |",
              "|---|---:|" + "---:|" * len(names)]
    for (cat, pid), v in pairs.items():
        s = v["sift"]["time_s"]
        lines.append(f"| {cat} {pid} | {s:.2f} | " + " | ".join(
            f"{v[n]['corner_error']:.2f}, {v[n]['time_s'] / s:.1f}×" for n in names) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", default="scene-disjoint")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--skip", type=int, default=0, help="leave out the first SKIP pairs of each category")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--categories", default=None, help="comma-separated categories to keep")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of UFM (default 1)")
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME:KEY=VAL,... preset fields of `pair`, matcher options, study rules")
    ap.add_argument("--no-before", action="store_true", help="leave out the variant without the speed settings")
    ap.add_argument("--markdown", default=None, help="also write the tables as markdown to this file")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    cats = [c.strip() for c in a.categories.split(",")] if a.categories else None
    variants = {} if a.no_before else {"before": BEFORE}
    variants.update(dict(_variant(v) for v in a.variant))
    variants["after"] = {}
    for fields in variants.values():
        split_variant(fields)  # unknown keys fail before any pair is loaded
    specs = make_pair_set(a.set, limit=None if a.limit is None else a.limit + a.skip, seed=a.seed, categories=cats)
    specs = skip_first(specs, a.skip)
    matchers = {"sift": build_matcher("sift")}
    for name, fields in variants.items():
        matchers[name] = build_variant(fields, a.threads)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load = [os.getloadavg()]
    rows = []
    for i, spec in enumerate(specs):
        pair = spec.load()
        for name, m in matchers.items():
            if i == 0:
                match_pair(m, pair)  # warm-up, untimed
            cpu = time.process_time()
            res, secs, _ = match_pair(m, pair)
            cpu = time.process_time() - cpu
            row = score_pair(pair, res, secs)
            row["cpu_s"] = cpu
            ex = res.extras
            row.update(matcher=name, hypothesis=ex.get("hypothesis"), gate=ex.get("hypothesis_gate"),
                       settled=ex.get("guided_settled"), fine_passes=ex.get("fine_passes"),
                       recheck=ex.get("recheck"), radius1=ex.get("study_radius1"),
                       support1=ex.get("study_support1"), n_coarse=ex.get("n_coarse"))
            rows.append(row)
            print(f"{name:10s} {pair.category}/{pair.id}: corner error {row['corner_error']:.2f} px, {secs:.2f} s "
                  f"({cpu:.2f} s CPU)", flush=True)
        load.append(os.getloadavg())
    summary, ratio = summarise(rows, matchers)
    out = {"set": a.set, "limit": a.limit, "skip": a.skip, "seed": a.seed, "threads": a.threads, "variants": variants,
           "started": started, "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "load_average": os.getloadavg(), "load_range_1min": [min(x[0] for x in load), max(x[0] for x in load)],
           "pairs": rows, "summary": summary, "median_time_over_sift": ratio,
           "median_cpu_over_sift": {n: _median_ratio(rows, n, "cpu_s") for n in ratio},
           "median_cpu_over_after": {n: _median_ratio(rows, n, "cpu_s", "after") for n in ratio},
           "median_sift_s": float(np.median([r["time_s"] for r in rows if r["matcher"] == "sift"]))}
    with open(a.json, "w") as f:
        json.dump(out, f, indent=1, default=float)
    if a.markdown:
        with open(a.markdown, "w") as f:
            f.write(markdown(out) + "\n")
    for name in matchers:
        s = summary[name]["overall"]
        print(f"{name:10s} AUC@3/5/10 {s['auc@3']:.1f} / {s['auc@5']:.1f} / {s['auc@10']:.1f}, success "
              f"{100 * s['success_rate']:.0f} %, median CE {s['median_corner_error']:.2f} px, "
              f"{s['time_per_pair_s']:.2f} s a pair (mean)")
    print("median over pairs of the time over SIFT's:", {k: round(v, 2) for k, v in ratio.items()})
    print("the same of the CPU time:", {k: round(v, 2) for k, v in out["median_cpu_over_sift"].items()})


if __name__ == "__main__":
    main()
