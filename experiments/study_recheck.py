"""When the UFM matcher should search further on a pair of one modality: rules on the same candidates.

The matcher runs once per pair with every hypothesis forced on (the recheck's test of the first set
is computed and recorded, then treated as failed, so the network at ``RECHECK_SIDES`` 512, 224, 192,
160 and 128 px and the structural matcher all give a guided, verified candidate); each candidate then
gets the fine pass, as the one kept would, and its corner error against the truth. Rules pick one
candidate per pair as ``Matcher._choose`` does (most matches on one MAGSAC++ homography at 3 px,
ties to the earlier) among those they allow:

- ``first set only``: no recheck (the matcher before session 14 on these pairs);
- ``recheck``: the first set when the images confirm it, else every candidate; on one-modality pairs
  the matcher's own test, as shipped (local phase correlation after its homography: >= 8 windows of
  128 px, median <= 3 px; ``ufm_coreg.matching.content``), on cross-modal pairs the study's
  orientation gate (below; not shipped);
- ``always``: every candidate on every pair;
- ``recheck, no structural`` and ``recheck, shipped sides only``: the recheck without the structural
  candidate, or without the 512-px side;
- ``recheck, chosen by the images``: the recheck, but among the candidates the one whose homography
  the images confirm best (the smallest phase-correlation residual in at least 8 windows, the
  recheck's own measure; the most-supported when none is measured), on one-modality pairs.

Scores: homography AUC@3/5/10 and success (< 10 px) after the fine pass, per seed and pooled (per
category and pooled when several categories are studied); and how many pairs each rule searched
further (its cost: every hypothesis costs about one more pass).

Cross-modal categories (``--categories Optical-Map ...``) are not rechecked by the matcher: phase
correlation compares intensities. For them the study puts a gate of the same kind in its place, the
engine's contrast-invariant content check (``ufm_coreg.geo.similarity.window_peaks``: in ~128-px
windows, is the gradient-orientation similarity peak of the pair at the first set's homography,
searched ± 8 px?): confirmed when at least :data:`ORIENT_MIN` windows, and half of those measured,
peak within :data:`ORIENT_PX` px of it, not on the search's edge and standing :data:`ORIENT_Z` robust
deviations out of the surface. It is a candidate rule, not what the matcher runs.

    python experiments/study_recheck.py --seeds 0 1 --json OUT.json
    python experiments/study_recheck.py --seeds 0 1 --categories Optical-Map Optical-Depth Optical-Infrared Nighttime

Reads the data folder only (``UFM_COREG_DATA`` or ``../shared/data``). At most 12 min a seed on the
20 SRIF Optical-Optical validation pairs (product regime; 10.3 min a seed in session 17 with the
images rule's residuals) and 8 min a seed on the four cross-modal
categories' 80 on this project's 2-core machine (measured in session 14 before a redundant fine pass
of the kept candidate was removed from the script; its tables are unchanged by that).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from study_verify_rules import auc_cell, corner_error  # noqa: E402

ALL = ("network", "network@224", "network@192", "network@160", "network@128", "network@512", "structural")
#: the cross-modal gate's settings (see the module's text)
ORIENT_PX, ORIENT_Z, ORIENT_MIN, ORIENT_SEARCH = 2.0, 2.0, 3, 8


def orientation_check(peaks) -> dict:
    """The cross-modal gate on ``window_peaks`` items (``distance_px``, ``peak_z``, ``on_border``)."""
    good = sum(1 for p in peaks if p["distance_px"] <= ORIENT_PX and not p["on_border"] and p["peak_z"] >= ORIENT_Z)
    return {"kind": "orientation", "windows": len(peaks), "agree": good,
            "confirmed": good >= ORIENT_MIN and good >= 0.5 * len(peaks)}


def _orientation_peaks(images, mods, prepared, res) -> list:
    """``window_peaks`` of a first set's homography (image0 = moving, image1 = reference)."""
    import numpy as np

    from ufm_coreg.geo.homography import apply_homography, estimate_homography
    from ufm_coreg.geo.similarity import window_peaks
    from ufm_coreg.modalities import normalize

    H = estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)[0] if len(res) >= 4 else None
    if H is None:
        return []
    Hi = np.linalg.inv(H)  # reference pixels -> moving pixels
    (p0, p1), (i0, i1) = prepared, images
    mn, rn = normalize(np.asarray(i0), mods[0], p0.valid), normalize(np.asarray(i1), mods[1], p1.valid)
    return window_peaks(mn, p0.valid, (0, 0), rn, p1.valid, (0, 0), lambda q: apply_homography(Hi, q), ORIENT_SEARCH)


#: the "by the images" rule: a candidate's own phase-correlation residual counts with at least as
#: many windows as the recheck's confirmation needs
from ufm_coreg.matching.content import MIN_WINDOWS as IMAGES_MIN_WINDOWS  # noqa: E402


def rules() -> dict:
    """name -> (allowed candidates, whether the images' confirmation keeps the first set[, choice])."""
    return {"first set only": (("network",), True), "recheck": (ALL, True), "always": (ALL, False),
            "recheck, no structural": (ALL[:-1], True), "recheck, shipped sides only": (ALL[:5], True),
            "recheck, chosen by the images": (ALL, True, "images")}


def pick(row: dict, allowed, gated: bool, choice: str = "support") -> str:
    """The candidate a rule keeps for one pair ``row`` (``{"check": {...}, "candidates": {name:
    {"support", "error"[, "residual_px", "windows"]}}}``): the most-supported (``choice="support"``,
    the matcher's ``_choose``), or (``"images"``) the one whose homography leaves the smallest
    phase-correlation residual in at least ``IMAGES_MIN_WINDOWS`` windows, the most-supported when
    none has that many."""
    if gated and row["check"]["confirmed"]:
        return "network"
    names = [n for n in row["candidates"] if n in allowed]  # the matcher's order: ties keep the earlier
    if choice == "images":
        measured = [n for n in names if (row["candidates"][n].get("windows") or 0) >= IMAGES_MIN_WINDOWS
                    and row["candidates"][n].get("residual_px") is not None]
        if measured:
            return min(measured, key=lambda n: row["candidates"][n]["residual_px"])
    return max(names, key=lambda n: row["candidates"][n]["support"])


def table(rows: list) -> str:
    """Rules × (seeds, or categories when there are several) and pooled."""
    cats = list(dict.fromkeys(r["category"] for r in rows))
    key, groups = ("category", cats) if len(cats) > 1 else ("seed", sorted({r["seed"] for r in rows}))
    head = [str(g) if key == "category" else f"seed {g}" for g in groups] + ["pooled", "pairs searched further"]
    lines = ["| rule | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for name, (allowed, gated, *choice) in rules().items():
        cells = []
        for g in groups + [None]:
            rr = [r for r in rows if g is None or r[key] == g]
            cells.append(auc_cell(r["candidates"][pick(r, allowed, gated, *choice)]["error"] for r in rr))
        further = sum(len(allowed) > 1 and not (gated and r["check"]["confirmed"]) for r in rows)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {further} of {len(rows)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--categories", nargs="+", default=["Optical-Optical"])
    ap.add_argument("--limit", type=int, default=None, help="at most N pairs per category")
    ap.add_argument("--json", type=Path, help="write every pair's check and candidates here")
    args = ap.parse_args(argv)
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.eval.pairs import srif_product_pairs
    from ufm_coreg.matching import ufm as U

    seen: dict = {}
    check, choose, fine = U.Matcher._check, U.Matcher._choose, U.Matcher._fine

    def spy_check(self, images, mods, prepared, res):
        out = check(self, images, mods, prepared, res)
        if out is not None:
            seen["check"] = dict(out, kind="phase")
        elif self.preset.guided:  # a cross-modal pair: the study's orientation gate in place of the recheck's
            seen["check"] = orientation_check(_orientation_peaks(images, mods, prepared, res))
        else:
            return None
        return {"windows": 0, "residual_px": None, "confirmed": False}  # every hypothesis runs

    def spy_choose(candidates):
        seen["sets"] = dict(candidates)
        out = choose(candidates)
        seen["support"] = dict(out.extras["hypothesis_support"])
        return out

    def spy_fine(self, images, mods, prepared, res):
        sets = seen.get("sets", {"network": res})
        if mods[0] == mods[1]:  # each candidate's own residual by the images (the recheck's measure)
            seen["images"] = {n: check(self, images, mods, prepared, r) for n, r in sets.items()}
        seen["fine"] = {n: fine(self, images, mods, prepared, r) for n, r in sets.items()}
        return seen["fine"][res.extras.get("hypothesis", "network")]  # the kept candidate's, not passed twice

    U.Matcher._check, U.Matcher._choose, U.Matcher._fine = spy_check, staticmethod(spy_choose), spy_fine
    try:
        matcher = build_matcher("ufm")
        rows = []
        t0 = time.perf_counter()
        for seed in args.seeds:
            for spec in srif_product_pairs(categories=args.categories, limit=args.limit, seed=seed):
                p = spec.load()
                seen.clear()
                final = matcher.match(p.image0, p.image1, tuple(p.modalities), p.mask0, p.mask1)
                if seen.get("check") is None:
                    continue  # no first set checked (the matcher not guided)
                shape = p.image0.shape[:2]
                if "sets" in seen:
                    cands = {n: {"support": int(seen["support"][n]),
                                 "error": corner_error(seen["fine"][n], p.H_gt, shape),
                                 **{k: (seen.get("images") or {}).get(n, {}).get(k) for k in ("residual_px", "windows")}}
                             for n in seen["sets"]}
                else:  # no hypothesis changed the network's input: one candidate
                    cands = {"network": {"support": 0, "error": corner_error(final, p.H_gt, shape)}}
                rows.append({"category": spec.category, "pair": spec.id, "seed": seed, "check": seen["check"],
                             "candidates": cands})
                print(json.dumps(rows[-1]), flush=True)
    finally:
        U.Matcher._check, U.Matcher._choose, U.Matcher._fine = check, staticmethod(choose), fine
    out = table(rows)
    print(f"\nSRIF product regime, {', '.join(args.categories)}, seeds {args.seeds}: AUC@3 / 5 / 10 and success "
          f"after the fine pass, {len(rows)} pairs, {time.perf_counter() - t0:.0f} s\n")
    print(out)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "table": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
