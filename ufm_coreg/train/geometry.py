"""Exact 3×3 homography algebra for training pairs (numpy only).

Convention (DESIGN.md): x = column, y = row, 0-based, the centre of the top-left pixel is (0, 0).
Every geometric operation is a 3×3 matrix ``T`` acting on homogeneous column vectors ``[x, y, 1]``.
A *sampling map* ``T: out px -> src px`` defines an output image by ``out(p) = src(T p)``; this is what
``cv2.warpPerspective(src, T, ..., flags=WARP_INVERSE_MAP)`` computes (OpenCV places pixel centres at
integer coordinates, as we do). Composition is plain matrix product, so a chain of augmentations on
top of a pair's ground truth stays exact.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = [
    "translation",
    "scaling",
    "rotation",
    "mirror",
    "flip",
    "rot90",
    "about",
    "similarity",
    "apply",
    "local_scale",
    "warp_image",
    "warp_mask",
    "grid_homography",
    "fit_homography",
    "is_affine",
]


def translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def scaling(sx: float, sy: float | None = None) -> np.ndarray:
    sy = sx if sy is None else sy
    return np.diag([float(sx), float(sy), 1.0])


def rotation(deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about the origin (positive = clockwise on screen, y pointing down)."""
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def about(M: np.ndarray, cx: float, cy: float) -> np.ndarray:
    """``M`` applied about the point (cx, cy) instead of the origin."""
    return translation(cx, cy) @ M @ translation(-cx, -cy)


def mirror(width: int) -> np.ndarray:
    """Left-right mirror of an image ``width`` pixels wide: x -> (w - 1) - x (its own inverse)."""
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def flip(height: int) -> np.ndarray:
    """Up-down flip of an image ``height`` pixels high: y -> (h - 1) - y (its own inverse)."""
    return np.array([[1.0, 0.0, 0.0], [0.0, -1.0, height - 1.0], [0.0, 0.0, 1.0]])


def rot90(k: int, shape: Sequence[int]) -> np.ndarray:
    """Sampling map of ``np.rot90(img, k)`` for an image of ``shape`` (h, w): out px -> src px.

    ``np.rot90(img, 1)[r, c] == img[c, w - 1 - r]``, i.e. out (x, y) samples src (w - 1 - y, x).
    """
    h, w = int(shape[0]), int(shape[1])
    k %= 4
    M = np.eye(3)
    ch, cw = h, w
    for _ in range(k):
        one = np.array([[0.0, -1.0, cw - 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        M = M @ one
        ch, cw = cw, ch
    return M


def similarity(deg: float = 0.0, scale: float = 1.0, shift: Sequence[float] = (0.0, 0.0),
               centre: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """Rotation ``deg`` and isotropic ``scale`` about ``centre``, then a translation ``shift``."""
    return translation(*shift) @ about(rotation(deg) @ scaling(scale), *centre)


def apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3×3 homography to (N, 2) points; returns (N, 2) float64."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    q = np.c_[pts, np.ones(len(pts))] @ np.asarray(H, dtype=np.float64).T
    return q[:, :2] / q[:, 2:3]


def local_scale(H: np.ndarray, pt: Sequence[float]) -> float:
    """Source pixels per output pixel of the sampling map ``H`` near ``pt`` (sqrt of |det J|)."""
    x, y = float(pt[0]), float(pt[1])
    p = apply(H, np.array([[x, y], [x + 1.0, y], [x, y + 1.0]]))
    J = np.stack([p[1] - p[0], p[2] - p[0]], axis=1)
    return float(math.sqrt(abs(np.linalg.det(J))))


def is_affine(H: np.ndarray, tol: float = 1e-12) -> bool:
    H = np.asarray(H, dtype=np.float64)
    return abs(H[2, 0]) < tol and abs(H[2, 1]) < tol and abs(H[2, 2] - 1.0) < tol


def warp_image(src: np.ndarray, T: np.ndarray, shape: Sequence[int], antialias: bool = True,
               linear: bool = True) -> np.ndarray:
    """``out(p) = src(T p)`` for ``p`` on an ``shape`` (h, w) grid; outside the source -> 0.

    ``src`` is H×W float32. With ``antialias``, a source that ``T`` shrinks by more than 1.25× is
    Gaussian-blurred first (sigma ≈ 0.5·sqrt(s² − 1)) so that downsampling does not alias.
    """
    import cv2

    h, w = int(shape[0]), int(shape[1])
    img = np.ascontiguousarray(src, dtype=np.float32)
    if antialias:
        s = local_scale(T, ((w - 1) / 2.0, (h - 1) / 2.0))
        if s > 1.25:
            sigma = 0.5 * math.sqrt(s * s - 1.0)
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    flags = (cv2.INTER_LINEAR if linear else cv2.INTER_NEAREST) | cv2.WARP_INVERSE_MAP
    T = np.asarray(T, dtype=np.float64)
    if is_affine(T):
        return cv2.warpAffine(img, T[:2], (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return cv2.warpPerspective(img, T, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def warp_mask(valid: np.ndarray | None, T: np.ndarray, shape: Sequence[int], src_shape: Sequence[int]) -> np.ndarray:
    """Validity of ``out(p) = src(T p)``: ``T p`` lies inside the source (to within half a pixel) and,
    when ``valid`` is given, the nearest source pixel is valid. Returns bool (h, w)."""
    h, w = int(shape[0]), int(shape[1])
    sh, sw = int(src_shape[0]), int(src_shape[1])
    ys, xs = np.mgrid[0:h, 0:w]
    q = apply(T, np.c_[xs.ravel(), ys.ravel()])
    inside = (q[:, 0] >= -0.5) & (q[:, 0] < sw - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] < sh - 0.5)
    if valid is not None:
        xi = np.clip(np.floor(q[:, 0] + 0.5).astype(np.int64), 0, sw - 1)
        yi = np.clip(np.floor(q[:, 1] + 0.5).astype(np.int64), 0, sh - 1)
        inside &= np.asarray(valid, dtype=bool)[yi, xi]
    return inside.reshape(h, w)


def grid_homography(transform_a, transform_b) -> np.ndarray:
    """Pixel map A -> B for two rasters in the same CRS given their affine geotransforms.

    rasterio transforms use the corner convention (pixel centre (x, y) is at ``t * (x + 0.5, y + 0.5)``),
    so ``H = C⁻¹ · T_b⁻¹ · T_a · C`` with ``C`` the +0.5 shift.
    """
    def m(t):
        return np.array([[t.a, t.b, t.c], [t.d, t.e, t.f], [0.0, 0.0, 1.0]], dtype=np.float64)

    C = translation(0.5, 0.5)
    return np.linalg.inv(C) @ np.linalg.inv(m(transform_b)) @ m(transform_a) @ C


def fit_homography(pts_a: np.ndarray, pts_b: np.ndarray, model: str = "homography") -> tuple[np.ndarray, float]:
    """Least-squares fit of landmarks ``pts_b ≈ H(pts_a)``; returns (H, RMS residual in B pixels).

    ``model``: ``"shift"`` (≥ 1 point), ``"affine"`` (≥ 3) or ``"homography"`` (≥ 4, normalised DLT).
    """
    a = np.asarray(pts_a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(pts_b, dtype=np.float64).reshape(-1, 2)
    n = len(a)
    need = {"shift": 1, "affine": 3, "homography": 4}
    if model not in need:
        raise ValueError(f"unknown landmark model {model!r}; use shift, affine or homography")
    if n < need[model] or len(b) != n:
        raise ValueError(f"{model} needs at least {need[model]} landmark pairs, got {n}")
    if model == "shift":
        d = (b - a).mean(axis=0)
        H = translation(d[0], d[1])
    elif model == "affine":
        X = np.c_[a, np.ones(n)]
        sol, *_ = np.linalg.lstsq(X, b, rcond=None)
        H = np.vstack([sol.T, [0.0, 0.0, 1.0]])
    else:
        def norm(p):
            c = p.mean(axis=0)
            s = math.sqrt(2.0) / max(np.sqrt(((p - c) ** 2).sum(axis=1)).mean(), 1e-12)
            return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])

        Na, Nb = norm(a), norm(b)
        an, bn = apply(Na, a), apply(Nb, b)
        rows = []
        for (x, y), (u, v) in zip(an, bn):
            rows.append([-x, -y, -1, 0, 0, 0, u * x, u * y, u])
            rows.append([0, 0, 0, -x, -y, -1, v * x, v * y, v])
        _, _, vt = np.linalg.svd(np.asarray(rows))
        Hn = vt[-1].reshape(3, 3)
        H = np.linalg.inv(Nb) @ Hn @ Na
        H = H / H[2, 2]
    rms = float(np.sqrt(((apply(H, a) - b) ** 2).sum(axis=1).mean()))
    return H, rms
