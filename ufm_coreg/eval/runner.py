"""Run matchers over evaluation pairs and score them.

Per pair and matcher: MMA@1..10, the homography estimated on the matches (MAGSAC, 3 px) and its mean
corner error against ``H_gt``, success (corner error < 10 px), the number of matches and inliers,
H/V/HV RMSE of the sub-pixel matches and the time spent in ``match``. Aggregated per (set, category)
and per set over all categories: homography AUC@3/5/10 (percent), mean MMA, median corner error,
success rate, matches and inliers per pair, time per pair, FPS and the weights size (MB) when the
matcher has a weights file (attribute ``weights_path``).

Rotation search (``rotation_search=True``): image1 is also matched at 90/180/270° (and any extra
``rotation_angles``); keypoints are mapped back to image1's frame and the rotation whose MAGSAC fit has
the most inliers is kept, or, for a matcher that reports ``extras["support"]`` (UFM: its matches on one
homography before the fine pass, which densifies any model), the one with the most support. Time per
pair then includes every rotation.
"""
from __future__ import annotations

import logging
import math
import os
import time
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..geo.homography import apply_homography, estimate_homography
from ..matching.base import MatchResult
from ..progress import NullReporter, check_cancelled
from . import metrics as M

__all__ = ["rotate_image", "match_pair", "score_pair", "aggregate", "evaluate", "MMA_THRESHOLDS"]

log = logging.getLogger(__name__)

MMA_THRESHOLDS = tuple(range(1, 11))
AUC_THRESHOLDS = (3, 5, 10)
#: matchers that need both tiles on one grid (same size): image pairs of different sizes are padded
#: at the bottom/right with invalid pixels for them (pixel coordinates do not change)
SAME_SIZE_MATCHERS = {"classical", "structural"}


def _pad_to(image: np.ndarray, mask: np.ndarray | None, shape: tuple[int, int]):
    h, w = image.shape[:2]
    H, W = shape
    if (h, w) == (H, W):
        return image, mask
    pad = [(0, H - h), (0, W - w)] + [(0, 0)] * (image.ndim - 2)
    valid = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    return np.pad(image, pad), np.pad(valid, [(0, H - h), (0, W - w)])


def rotate_image(image: np.ndarray, angle_deg: float, mask: np.ndarray | None = None):
    """Rotate ``image`` counter-clockwise (as displayed) by ``angle_deg`` onto a canvas that holds it all.

    Returns ``(rotated, rotated_mask, R)`` where R (3×3) maps original pixels (x, y) to rotated pixels.
    Multiples of 90° are exact (``np.rot90``); other angles are resampled bilinearly and the mask marks
    the pixels that came from inside the image (and inside ``mask``).
    """
    img = np.asarray(image)
    h, w = img.shape[:2]
    valid = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    a = float(angle_deg) % 360.0
    k = int(round(a / 90.0)) % 4
    if abs(a - 90.0 * round(a / 90.0)) < 1e-9:
        R = np.eye(3)
        hh, ww = h, w
        for _ in range(k):  # np.rot90 once: (x, y) -> (y, W - 1 - x), shape (h, w) -> (w, h)
            R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, ww - 1.0], [0.0, 0.0, 1.0]]) @ R
            hh, ww = ww, hh
        return np.ascontiguousarray(np.rot90(img, k)), np.ascontiguousarray(np.rot90(valid, k)), R
    from .pairs import translation, warp_with_homography

    t = math.radians(a)
    c, s = math.cos(t), math.sin(t)
    # counter-clockwise on screen with y pointing down: x' = c x + s y, y' = -s x + c y
    Rl = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    rc = apply_homography(Rl, corners)
    lo, hi = rc.min(axis=0), rc.max(axis=0)
    R = translation(-lo[0], -lo[1]) @ Rl
    out_w, out_h = int(math.ceil(hi[0] - lo[0])) + 1, int(math.ceil(hi[1] - lo[1])) + 1
    src = img if img.dtype in (np.uint8, np.uint16, np.int16, np.float32, np.float64) else img.astype(np.float32)
    out, ok = warp_with_homography(src, np.linalg.inv(R), (out_h, out_w), src_valid=valid)
    return out, ok, R


def _fit(result: MatchResult, threshold: float):
    return estimate_homography(result.keypoints0, result.keypoints1, "magsac", threshold)


def match_pair(
    matcher,
    pair,
    rotation_search: bool = False,
    rotation_angles: Sequence[float] = (0, 90, 180, 270),
    ransac_threshold: float = 3.0,
) -> tuple[MatchResult, float, dict]:
    """Match one :class:`~ufm_coreg.eval.pairs.EvalPair`; returns ``(result, seconds, info)``.

    With ``rotation_search`` image1 is matched at each angle, keypoints1 are mapped back to image1's
    frame, and the result with the most MAGSAC inliers, or the most ``extras["support"]`` where the
    matcher reports it (ties: the highest summed inlier confidence), is
    returned (``info["rotation"]`` = the angle image1 was rotated by, counter-clockwise as displayed).
    """
    angles = list(rotation_angles) if rotation_search else [0]
    same_size = getattr(matcher, "name", "") in SAME_SIZE_MATCHERS
    best, best_inl, best_angle = None, (-1, 0.0), 0.0
    t0 = time.perf_counter()
    for ang in angles:
        if ang % 360 == 0:
            img1, m1, R = pair.image1, pair.mask1, np.eye(3)
        else:
            img1, m1, R = rotate_image(pair.image1, ang, pair.mask1)
        img0, m0 = pair.image0, pair.mask0
        if same_size and img0.shape[:2] != img1.shape[:2]:
            shape = (max(img0.shape[0], img1.shape[0]), max(img0.shape[1], img1.shape[1]))
            img0, m0 = _pad_to(img0, m0, shape)
            img1, m1 = _pad_to(img1, m1, shape)
        res = matcher.match(img0, img1, tuple(pair.modalities), m0, m1)
        if ang % 360 != 0 and len(res):
            res = MatchResult(res.keypoints0, apply_homography(np.linalg.inv(R), res.keypoints1),
                              res.confidence, res.sigma2, res.extras)
        if len(angles) > 1:
            _, inl = _fit(res, ransac_threshold)
            # most inliers (a matcher's own ``support`` where it reports one: UFM's count before its
            # fine pass, which densifies any model); ties broken by the inliers' summed confidence
            n_inl = (int(res.extras.get("support", inl.sum())), float(res.confidence[inl].sum()))
        else:
            n_inl = (0, 0.0)
        if best is None or n_inl > best_inl:
            best, best_inl, best_angle = res, n_inl, float(ang)
    elapsed = time.perf_counter() - t0
    return best, elapsed, {"rotation": best_angle}


def score_pair(pair, result: MatchResult, seconds: float, ransac_threshold: float = 3.0,
               success_px: float = 10.0, fit_model: str = "homography") -> dict:
    """The per-pair row: MMA curve, corner error, success, counts, H/V/HV RMSE, time. ``fit_model``:
    the model fitted to the matches for the corner error (``homography``, the protocol of the tables;
    ``affine`` or ``similarity``, the SRIF truth's own model, as a diagnostic; ``auto``, the model the
    matches choose by GRIC, :func:`ufm_coreg.eval.metrics.select_model`)."""
    k0, k1 = result.keypoints0, result.keypoints1
    if fit_model == "auto":
        H, inl, chosen = M.select_model(k0, k1, ransac_threshold)
    else:
        H, inl = estimate_homography(k0, k1, "magsac", ransac_threshold, model=fit_model)
        chosen = fit_model if H is not None else None
    ce = M.corner_error(H, pair.H_gt, pair.image0.shape[:2])
    h_r, v_r, hv_r = M.hv_rmse(k0, k1, pair.H_gt)
    return {
        "set": pair.set_name,
        "category": pair.category,
        "id": pair.id,
        "shape0": list(pair.image0.shape[:2]),
        "shape1": list(pair.image1.shape[:2]),
        "n_matches": int(len(k0)),
        "n_inliers": int(inl.sum()),
        "fit": chosen,
        "mma": [float(v) for v in M.mma(k0, k1, pair.H_gt, MMA_THRESHOLDS)],
        "corner_error": float(ce),
        "success": bool(ce < success_px),
        "H_rmse": h_r,
        "V_rmse": v_r,
        "HV_rmse": hv_r,
        "time_s": float(seconds),
    }


def _nanmean(vals) -> float:
    a = np.asarray([v for v in vals if v is not None], float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def aggregate(rows: Sequence[dict], weights_mb: float | None = None) -> dict:
    """Summary of per-pair rows of one matcher (any grouping)."""
    n = len(rows)
    if n == 0:
        return {"n_pairs": 0}
    ce = np.array([r["corner_error"] for r in rows], float)
    mma = np.array([r["mma"] for r in rows], float).mean(axis=0)
    t = np.array([r["time_s"] for r in rows], float)
    auc = M.homography_auc(ce, AUC_THRESHOLDS)
    mean_t = float(t.mean())
    return {
        "n_pairs": n,
        "auc@3": auc[0],
        "auc@5": auc[1],
        "auc@10": auc[2],
        "mma": [float(v) for v in mma],
        "mma@1": float(mma[0]),
        "mma@3": float(mma[2]),
        "mma@5": float(mma[4]),
        "median_corner_error": float(np.median(ce)),
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "matches_per_pair": float(np.mean([r["n_matches"] for r in rows])),
        "inliers_per_pair": float(np.mean([r["n_inliers"] for r in rows])),
        "H_rmse": _nanmean(r["H_rmse"] for r in rows),
        "V_rmse": _nanmean(r["V_rmse"] for r in rows),
        "HV_rmse": _nanmean(r["HV_rmse"] for r in rows),
        "time_per_pair_s": mean_t,
        "fps": float(1.0 / mean_t) if mean_t > 0 else float("inf"),
        "weights_mb": weights_mb,
    }


def summarize(rows: Sequence[dict], weights_mb: Mapping[str, float | None] | None = None) -> dict:
    """``summary[matcher][set]["overall" | category]`` = :func:`aggregate` of per-pair rows (each
    with ``matcher``, ``set`` and ``category``); ``weights_mb``: matcher -> weights size."""
    summary: dict = {}
    for name in dict.fromkeys(r["matcher"] for r in rows):
        wmb = (weights_mb or {}).get(name)
        mrows = [r for r in rows if r["matcher"] == name]
        per_set: dict = {}
        for set_name in dict.fromkeys(r["set"] for r in mrows):
            srows = [r for r in mrows if r["set"] == set_name]
            entry = {cat: aggregate([r for r in srows if r["category"] == cat], wmb)
                     for cat in dict.fromkeys(r["category"] for r in srows)}
            entry["overall"] = aggregate(srows, wmb)
            per_set[set_name] = entry
        summary[name] = per_set
    return summary


def _weights_mb(matcher) -> float | None:
    for attr in ("weights_path", "weights_file"):
        p = getattr(matcher, attr, None)
        if p:
            try:
                return os.path.getsize(p) / 1e6
            except OSError:
                return None
    return None


def describe_matcher(matcher) -> str:
    """The matcher's settings as its ``repr`` says them (the UFM matcher's effective options, defaults
    included), or its class name when it has no ``repr`` of its own: recorded in every result so that
    runs of different versions say what they compared."""
    if type(matcher).__repr__ is not object.__repr__:
        return repr(matcher)
    return type(matcher).__name__


#: (set-name prefix, category) -> what the report says about that category's ground truth when it is
#: scored (each from an audit in experiments/, docs/MODEL.md "Ground truth of the SRIF data")
TRUTH_NOTES = {
    ("srif-product", "Optical-Map"):
        "Optical-Map pairs are pixel-aligned (identity ground truth) in SRIF: they are scored in the product "
        "regime only, where the small similarity is the whole motion. That truth is itself about 2-3 px off "
        "in y (experiments/audit_srif_map_offset.py; docs/MODEL.md, \"Ground truth of the SRIF data\").",
    ("srif", "Optical-Optical"):
        "SRIF's Optical-Optical truth leaves 8-14 px of local misalignment on 4-6 of the 20 validation pairs "
        "(145, 148, 152, 153; 141 and 147 on some warp seeds) and 3.9 px or more on 9 of them, measured by "
        "phase correlation without any matcher (experiments/audit_srif_residual.py; docs/MODEL.md, "
        "\"Ground truth of the SRIF data\"): corner errors of a few pixels there are partly the truth's.",
    ("srif", "Optical-SAR"):
        "SRIF's Optical-SAR truth does not describe its images (experiments/audit_srif_gt.py; docs/MODEL.md, "
        "\"Ground truth of the SRIF data\"): every matcher scores about 0 there; the same-grid S1<->S2 pairs are "
        "the Optical-SAR measure.",
    ("scene-disjoint", "Optical-Optical"):
        "SRIF's Optical-Optical truth leaves 8-14 px of local misalignment on 4-6 of the 20 validation pairs "
        "(docs/MODEL.md, \"Ground truth of the SRIF data\"): corner errors of a few pixels there are partly the truth's.",
    ("scene-disjoint", "Optical-Map"):
        "SRIF Optical-Map's identity truth is about 2-3 px off in y (docs/MODEL.md, \"Ground truth of the SRIF data\").",
    ("scene-disjoint", "S1-S2 (Volkov Texas)"):
        "Volkov's pairs are aligned to about 1-3 px only: their truth is the folder's per-pair residual estimate "
        "(mutual information; residual_offset_diagnostics.tsv), kept where a second estimator agrees within 1.5 px; "
        "terrain distortion of up to a few px remains on the 'agree_only' pairs, so AUC@3 there is partly the truth's.",
    ("scene-disjoint", "Thermal-Visible (TNO)"):
        "TNO's registration is its publisher's and is not confirmed at pixel level (phase-correlation checks of the "
        "folder find 0.2-4.5 px on these pairs): AUC@3 and AUC@5 there are partly the truth's.",
}


def _holdout_notes(matchers: Mapping[str, object], rows: Sequence[dict]) -> list[str]:
    """A note for each matcher whose weights were not trained with ``data.holdout: scene-disjoint``
    when the ``scene-disjoint`` set is scored: its training may have seen the set's scenes."""
    if not any(r["set"] == "scene-disjoint" for r in rows):
        return []
    notes = []
    for name, m in matchers.items():
        meta = getattr(getattr(m, "model", None), "weights_meta", None)
        if meta is None:
            continue
        cfg = meta.get("config")
        data = cfg.get("data", {}) if isinstance(cfg, dict) else {}
        if data.get("holdout") != "scene-disjoint":
            src = meta.get("sources", "unknown")
            src = ", ".join(map(str, src)) if isinstance(src, (list, tuple)) else src
            notes.append(f"The weights of matcher {name!r} were not trained with data.holdout: scene-disjoint: their "
                         "training data may hold scenes of the scene-disjoint set (their recorded sources: "
                         f"{src}).")
    return notes


def evaluate(
    matchers: Mapping[str, object],
    pairs: Iterable,
    rotation_search: bool = False,
    rotation_angles: Sequence[float] = (0, 90, 180, 270),
    ransac_threshold: float = 3.0,
    success_px: float = 10.0,
    warmup: bool = True,
    reporter=None,
    fit_model: str = "homography",
) -> dict:
    """Evaluate ``matchers`` (name -> matcher) on ``pairs`` (PairSpec or EvalPair items).

    Every pair is loaded once and given to each matcher in turn. ``warmup``: one untimed call per
    matcher on the first pair (model loading, lazy initialisation). Returns a JSON-serialisable dict:
    ``config``, ``pairs`` (one row per pair and matcher, with ``matcher``), ``summary``
    (``summary[matcher][set]["overall" | category]`` = :func:`aggregate`) and ``notes``.
    """
    reporter = reporter or NullReporter()
    specs = list(pairs)
    rows: list[dict] = []
    warmed: set[str] = set()
    for i, spec in enumerate(specs):
        check_cancelled(reporter)
        pair = spec.load() if hasattr(spec, "load") else spec
        reporter.progress(i / max(len(specs), 1), f"{pair.set_name} {pair.category} {pair.id}")
        for name, matcher in matchers.items():
            if warmup and name not in warmed:
                warmed.add(name)
                try:
                    match_pair(matcher, pair, False, (0,), ransac_threshold)
                except Exception:  # reported by the timed call below
                    pass
            try:
                res, secs, info = match_pair(matcher, pair, rotation_search, rotation_angles, ransac_threshold)
                row = score_pair(pair, res, secs, ransac_threshold, success_px, fit_model)
                row.update(info)
            except Exception as exc:  # a matcher crash on one pair is a failed pair, not a failed run
                log.warning("%s failed on %s/%s/%s: %s", name, pair.set_name, pair.category, pair.id, exc)
                row = score_pair(pair, MatchResult.empty(), 0.0, ransac_threshold, success_px, fit_model)
                row["error"] = f"{type(exc).__name__}: {exc}"
            row["matcher"] = name
            rows.append(row)
            log.info("%s %s/%s/%s: %d matches, corner error %.2f px, %.2f s", name, pair.set_name, pair.category,
                     pair.id, row["n_matches"], row["corner_error"], row["time_s"])
    reporter.progress(1.0, "evaluation done")
    summary = summarize(rows, {name: _weights_mb(m) for name, m in matchers.items()})
    notes = [note for (set_prefix, category), note in TRUTH_NOTES.items()
             if any(r["set"].startswith(set_prefix) and r["category"] == category for r in rows)]
    notes += _holdout_notes(matchers, rows)
    return {
        "config": {
            "rotation_search": bool(rotation_search),
            "rotation_angles": [float(a) for a in rotation_angles] if rotation_search else [0.0],
            "ransac": "MAGSAC homography + GRIC model selection" if fit_model == "auto" else f"MAGSAC {fit_model}",
            "fit_model": fit_model, "ransac_threshold_px": ransac_threshold,
            "success_px": success_px, "mma_thresholds_px": list(MMA_THRESHOLDS),
            "auc_thresholds_px": list(AUC_THRESHOLDS), "matchers": list(matchers),
            "matcher_settings": {name: describe_matcher(m) for name, m in matchers.items()},
        },
        "pairs": rows,
        "summary": summary,
        "notes": notes,
    }
