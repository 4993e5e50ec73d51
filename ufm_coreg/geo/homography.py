"""Planar projective geometry between two images: apply a 3×3 homography, fit one robustly.

Conventions (DESIGN.md): keypoints are (N, 2) arrays of (x = column, y = row), 0-based, the centre of
the top-left pixel is (0, 0). A homography maps image0 pixels to image1 pixels. OpenCV is imported
only inside :func:`estimate_homography`, so that applying a homography stays pure numpy.
"""
from __future__ import annotations

import logging

import numpy as np

__all__ = ["apply_homography", "estimate_homography", "MIN_POINTS"]

log = logging.getLogger(__name__)

#: the fewest matches each model needs
MIN_POINTS = {"homography": 4, "affine": 3, "similarity": 2}


def as_points(kpts) -> np.ndarray:
    """Keypoints as a float64 (N, 2) array."""
    return np.asarray(kpts, dtype=np.float64).reshape(-1, 2)


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) points with a 3×3 homography (projective division included)."""
    pts = as_points(pts)
    H = np.asarray(H, dtype=np.float64).reshape(3, 3)
    ph = np.c_[pts, np.ones(len(pts))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return ph[:, :2] / ph[:, 2:3]


def _cv2_method(method: str):
    import cv2

    methods = {
        "magsac": cv2.USAC_MAGSAC,
        "ransac": cv2.RANSAC,
        "usac": cv2.USAC_DEFAULT,
        "lmeds": cv2.LMEDS,
        "lsq": 0,
    }
    key = str(method).lower()
    if key not in methods:
        raise ValueError(f"unknown robust method {method!r}; use one of {', '.join(methods)}")
    return methods[key]


def estimate_homography(
    kpts0,
    kpts1,
    method: str = "magsac",
    threshold: float = 3.0,
    model: str = "homography",
    confidence: float = 0.9999,
    max_iters: int = 10000,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Robustly fit image0 -> image1 with OpenCV.

    ``model``: ``homography`` (≥ 4 matches), ``affine`` (≥ 3) or ``similarity`` (rotation + uniform
    scale + shift, ≥ 2). ``method``: ``magsac`` (cv2.USAC_MAGSAC, default), ``ransac``, ``usac``,
    ``lmeds`` or ``lsq`` (plain least squares). ``threshold``: inlier reprojection threshold in image1
    pixels.

    Returns ``(H, inliers)``: H a 3×3 float64 matrix (None when too few matches or the fit fails) and
    a boolean (N,) inlier mask (all False on failure).
    """
    import cv2

    if model not in MIN_POINTS:
        raise ValueError(f"unknown model {model!r}; use homography, affine or similarity")
    k0 = as_points(kpts0).astype(np.float32)
    k1 = as_points(kpts1).astype(np.float32)
    n = len(k0)
    fail = (None, np.zeros(n, dtype=bool))
    if n < MIN_POINTS[model] or len(k1) != n:
        return fail
    flag = _cv2_method(method)
    try:
        if model == "homography":
            H, mask = cv2.findHomography(
                k0, k1, flag, float(threshold), maxIters=int(max_iters), confidence=float(confidence)
            )
        else:
            fn = cv2.estimateAffine2D if model == "affine" else cv2.estimateAffinePartial2D
            if model == "similarity" and flag not in (0, cv2.RANSAC, cv2.LMEDS):
                # estimateAffinePartial2D has no USAC variants: fall back to RANSAC
                flag = cv2.RANSAC
            if flag == 0:
                # least squares: RANSAC with a threshold so large that every match is an inlier
                flag, threshold = cv2.RANSAC, 1e9
            A, mask = fn(
                k0, k1, method=flag, ransacReprojThreshold=float(threshold),
                maxIters=int(max_iters), confidence=float(confidence),
            )
            H = None if A is None else np.vstack([A, [0.0, 0.0, 1.0]])
    except cv2.error as exc:  # degenerate configurations
        log.debug("robust fit failed: %s", exc)
        return fail
    if H is None or mask is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return fail
    H = np.asarray(H, dtype=np.float64)
    H = H / H[2, 2]
    inliers = mask.reshape(-1).astype(bool)
    if method == "lsq":
        inliers = np.ones(n, dtype=bool)
    return H, inliers
