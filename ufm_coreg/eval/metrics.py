"""Pair-level matching metrics: MMA, corner error, homography AUC, H/V/HV RMSE, GRIC model selection.

Conventions (DESIGN.md): keypoints are (N, 2) arrays of (x = column, y = row), 0-based, the centre of
the top-left pixel is (0, 0). ``H_gt`` is a 3×3 homography mapping image0 pixels to image1 pixels, so
the reprojection error of a match is ``H_gt(kpts0) - kpts1`` in image1 pixels.

These functions are pure numpy (OpenCV only in the robust fit) so that training can call them for
validation without loading anything heavy. :func:`apply_homography` and :func:`estimate_homography`
live in :mod:`ufm_coreg.geo.homography` and are re-exported here.
"""
from __future__ import annotations

import logging
from typing import Iterable, Sequence

import numpy as np

from ..geo.homography import MIN_POINTS as _MIN_POINTS
from ..geo.homography import apply_homography, estimate_homography
from ..geo.homography import as_points as _as_points

__all__ = [
    "apply_homography",
    "reprojection_errors",
    "mma",
    "corner_error",
    "homography_auc",
    "hv_rmse",
    "estimate_homography",
    "select_model",
    "image_corners",
]

log = logging.getLogger(__name__)

DEFAULT_MMA_THRESHOLDS = tuple(range(1, 11))


def image_corners(shape: Sequence[int]) -> np.ndarray:
    """The four corner pixel centres (x, y) of an image of shape ``(h, w, ...)``:
    (0, 0), (w-1, 0), (w-1, h-1), (0, h-1)."""
    h, w = int(shape[0]), int(shape[1])
    return np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)


def reprojection_errors(kpts0, kpts1, H_gt) -> np.ndarray:
    """Signed errors (dx, dy) = H_gt(kpts0) - kpts1, (N, 2) in image1 pixels."""
    k0, k1 = _as_points(kpts0), _as_points(kpts1)
    if len(k0) != len(k1):
        raise ValueError(f"kpts0 and kpts1 differ in length ({len(k0)} vs {len(k1)})")
    return apply_homography(H_gt, k0) - k1


def mma(kpts0, kpts1, H_gt, thresholds: Iterable[float] = DEFAULT_MMA_THRESHOLDS) -> np.ndarray:
    """Mean matching accuracy: for each threshold t, the fraction of the putative matches whose
    reprojection distance ``|H_gt(kpts0) - kpts1|`` is <= t pixels. No matches gives zeros.

    Returns a float64 array with one value per threshold, in [0, 1].
    """
    thr = np.asarray(list(thresholds), dtype=np.float64)
    k0 = _as_points(kpts0)
    if len(k0) == 0:
        return np.zeros(len(thr))
    d = np.linalg.norm(reprojection_errors(k0, kpts1, H_gt), axis=1)
    d = np.where(np.isfinite(d), d, np.inf)
    return (d[:, None] <= thr[None, :]).mean(axis=0)


def corner_error(H_est, H_gt, shape0: Sequence[int]) -> float:
    """Mean distance (image1 px) between the four image0 corners mapped by ``H_est`` and by ``H_gt``.

    ``shape0`` is image0's ``(h, w)``; the corners are the corner pixel centres. ``H_est`` None (no
    estimate) or degenerate gives ``inf``.
    """
    if H_est is None:
        return float("inf")
    c = image_corners(shape0)
    d = np.linalg.norm(apply_homography(H_est, c) - apply_homography(H_gt, c), axis=1)
    if not np.all(np.isfinite(d)):
        return float("inf")
    return float(d.mean())


def homography_auc(errors, thresholds: Sequence[float] = (3, 5, 10)) -> list[float]:
    """Area under the cumulative corner-error curve up to each threshold, normalised by the threshold,
    in PERCENT (0-100). SuperGlue / LoFTR convention (``pose_auc`` / ``error_auc``): the recall curve
    starts at (0, 0), steps up by 1/N at each sorted error and is integrated with the trapezoid rule
    up to t. Failed pairs should be passed as ``inf`` (NaN counts as inf). Empty input gives zeros.
    """
    e = np.asarray(list(errors), dtype=np.float64).reshape(-1)
    if e.size == 0:
        return [0.0 for _ in thresholds]
    e = np.sort(np.where(np.isnan(e), np.inf, e))
    recall = (np.arange(len(e)) + 1) / len(e)
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        t = float(t)
        last = int(np.searchsorted(e, t))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out.append(float(np.trapezoid(r, x=x) / t * 100.0))
    return out


def hv_rmse(kpts0, kpts1, H_gt, max_error: float = 1.0) -> tuple[float, float, float]:
    """(H_rmse, V_rmse, HV_rmse) in pixels over the matches whose horizontal and vertical errors are
    both below ``max_error`` (1 px in §4.5 of the UFM paper):
    H = sqrt(mean dx²), V = sqrt(mean dy²), HV = sqrt(mean(dx² + dy²)). NaN when no match qualifies.
    """
    if len(_as_points(kpts0)) == 0:
        return (float("nan"),) * 3
    err = reprojection_errors(kpts0, kpts1, H_gt)
    ok = np.all(np.isfinite(err), axis=1) & (np.abs(err[:, 0]) < max_error) & (np.abs(err[:, 1]) < max_error)
    if not ok.any():
        return (float("nan"),) * 3
    dx2, dy2 = err[ok, 0] ** 2, err[ok, 1] ** 2
    return float(np.sqrt(dx2.mean())), float(np.sqrt(dy2.mean())), float(np.sqrt((dx2 + dy2).mean()))


#: free parameters of the models :func:`select_model` compares
_MODEL_PARAMS = {"similarity": 4, "affine": 6, "homography": 8}


def select_model(kpts0, kpts1, threshold: float = 3.0, models: Sequence[str] = ("similarity", "affine", "homography"),
                 ) -> tuple[np.ndarray | None, np.ndarray, str | None]:
    """A homography whose degrees of freedom the matches choose: Torr's GRIC over ``models``.

    The inliers are those of a MAGSAC++ homography at ``threshold`` px (:func:`estimate_homography`);
    each model is fitted to them by least squares and scored by GRIC (Torr 1998, "Geometric
    motion segmentation and model selection"): ``sum(min(e²/σ², 2·(r−d))) + log(r·n)·k`` with r = 4
    (two 2-D points a match), d = 2, k the model's free parameters and σ² from the homography's
    residuals (median e² / 1.386, the median of χ²₂; at least 0.05 px²). The term ``log(r)·d·n`` is the
    same for every model here and is left out. The simplest model wins unless a richer one explains
    the inliers better by more than its extra parameters cost, so a multi-temporal pair whose matches
    cover part of the image does not buy perspective terms from their noise.

    Returns ``(H, inliers, model)``: H 3×3 (None on failure, with model None), the homography's inlier
    mask, the chosen model's name.
    """
    k0, k1 = _as_points(kpts0), _as_points(kpts1)
    H, inl = estimate_homography(k0, k1, "magsac", threshold)
    if H is None or inl.sum() < _MIN_POINTS["homography"] + 1:
        return H, inl, (None if H is None else "homography")
    a, b = k0[inl], k1[inl]
    n = len(a)
    # least squares on the inliers (estimate_homography's "lsq": every match an inlier)
    fits = {m: estimate_homography(a, b, "lsq", model=m)[0] for m in models}
    res = {m: np.sum((apply_homography(F, a) - b) ** 2, axis=1) for m, F in fits.items() if F is not None}
    if "homography" not in res:
        return H, inl, "homography"
    sigma2 = max(float(np.median(res["homography"])) / 1.386, 0.05)
    r, d = 4, 2
    cap = 2.0 * (r - d)
    gric = {m: float(np.minimum(e / sigma2, cap).sum() + np.log(r * n) * _MODEL_PARAMS[m]) for m, e in res.items()}
    best = min(gric, key=lambda m: (gric[m], _MODEL_PARAMS[m]))
    log.debug("GRIC over %d inliers (sigma %.2f px): %s -> %s", n, sigma2 ** 0.5,
              {m: round(g, 1) for m, g in gric.items()}, best)
    return fits[best], inl, best
