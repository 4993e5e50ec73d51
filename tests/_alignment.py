"""Alignment check shared by the data tests: which small shift best correlates two images' gradients."""
from __future__ import annotations

import numpy as np


def gradient(a: np.ndarray) -> np.ndarray:
    import cv2

    a = cv2.GaussianBlur(np.asarray(a, np.float32), (0, 0), 1.5)
    return np.hypot(cv2.Sobel(a, cv2.CV_32F, 1, 0), cv2.Sobel(a, cv2.CV_32F, 0, 1))


def bounded_shift(a: np.ndarray, b: np.ndarray, radius: int = 8) -> float:
    """Length of the integer shift (searched ± ``radius`` px) that best correlates the gradient
    magnitudes of ``a`` and ``b`` (two images on one grid): about 0 for a pair that is aligned."""
    import cv2

    ga, gb = gradient(a), gradient(b)
    r = radius
    score = cv2.matchTemplate(gb, ga[r:-r, r:-r], cv2.TM_CCOEFF_NORMED)
    dy, dx = np.unravel_index(int(np.argmax(score)), score.shape)
    return float(np.hypot(dx - r, dy - r))


def similarity(deg: float, scale: float, tx: float, ty: float, c: float) -> np.ndarray:
    """3×3 similarity: rotation ``deg`` and ``scale`` about (c, c), then a shift (tx, ty) px."""
    t = np.radians(deg)
    R = np.array([[scale * np.cos(t), -scale * np.sin(t), 0], [scale * np.sin(t), scale * np.cos(t), 0], [0, 0, 1]])
    T = lambda x, y: np.array([[1, 0, x], [0, 1, y], [0, 0, 1.0]])  # noqa: E731
    return T(c + tx, c + ty) @ R @ T(-c, -c)


def apply_h(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points (n, 2) through the homography ``H``."""
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:]
