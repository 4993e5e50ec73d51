"""Known warps for the tile-level accuracy tests (shared by tests/geo/test_classical.py).

A warp is a function ``S(x, y) -> (sx, sy)``: the moving tile is sampled from the source image at
``S(p)``, ``M(p) = R(S(p))``. Content that lies at reference pixel ``q`` then appears in the moving
tile at ``p = S⁻¹(q)``, so the true transform (reference px → moving px) is ``T_true = S⁻¹`` and the
error of a fitted ``T`` at a check point ``q`` is ``S(T(q)) - q``.
"""
from __future__ import annotations

import numpy as np

SHIFT = (3.37, -5.62)


def warp(kind: str, h: int, w: int):
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    if kind == "identity":
        return lambda x, y: (x + 0.0, y + 0.0)
    if kind == "shift":
        dx, dy = SHIFT
        return lambda x, y: (x - dx, y - dy)
    if kind == "affine":  # 0.3° rotation, 0.2 % scale and a shift
        a, s = np.deg2rad(0.3), 1.002
        c, sn = np.cos(a) * s, np.sin(a) * s
        return lambda x, y: (cx + c * (x - cx) - sn * (y - cy) - 2.3, cy + sn * (x - cx) + c * (y - cy) + 1.7)
    if kind == "poly2":  # smooth 2nd-order distortion, up to ~4 px
        def f(x, y):
            u, v = (x - cx) / cx, (y - cy) / cy
            return (x - (1.2 + 2.0 * u * u - 1.5 * u * v + 0.8 * v), y - (-0.9 + 1.8 * v * v + 1.0 * u * v - 0.7 * u))
        return f
    raise ValueError(kind)


def fourier_shift(img: np.ndarray, d) -> np.ndarray:
    """``img`` sampled at ``p - d`` by an exact (band-limited, circular) Fourier shift."""
    h, w = img.shape
    f = np.fft.fft2(img.astype(np.float64))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    return np.fft.ifft2(f * np.exp(-2j * np.pi * (fx * d[0] + fy * d[1]))).real.astype(np.float32)


def synthesise(src: np.ndarray, kind: str):
    """Moving tile, its valid mask and ``S`` for warp ``kind`` applied to ``src``.

    The shift uses an exact Fourier shift; the other warps ``cv2.remap`` with Lanczos-4 (bicubic
    interpolation itself displaces fine texture by a few hundredths of a pixel, which would blur the
    truth at the accuracy these tests check).
    """
    import cv2

    h, w = src.shape
    s = warp(kind, h, w)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sx, sy = s(xx, yy)
    if kind == "shift":
        mov = fourier_shift(src, SHIFT)
    elif kind == "identity":
        mov = src.astype(np.float32).copy()
    else:
        mov = cv2.remap(src.astype(np.float32), sx.astype(np.float32), sy.astype(np.float32),
                        cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid = (sx >= 1) & (sx <= w - 2) & (sy >= 1) & (sy <= h - 2)
    return mov, valid, s


def check_points(h: int, w: int, n: int = 2000, margin: int = 40, seed: int = 7) -> np.ndarray:
    """Random check points inside the tile (not on the matcher's patch grid)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(margin, w - 1 - margin, n), rng.uniform(margin, h - 1 - margin, n)])


def error_at(T, s, q: np.ndarray) -> np.ndarray:
    """(N, 2) error ``S(T(q)) - q`` of a fitted transform at check points ``q``."""
    p = T(q)
    sx, sy = s(p[:, 0], p[:, 1])
    return np.column_stack([sx, sy]) - q
