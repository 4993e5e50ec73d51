"""Image similarity before and after a warp, the verdict's check that a correction helps.

On a few tiles the reference window is compared with the moving image sampled at the identity
("before") and at ``T`` ("after"), both normalised with their modality
(:func:`ufm_coreg.modalities.normalize`):

- same modality: NCC of the intensities (``ncc``);
- otherwise: gradient-orientation agreement (``orientation``), ``Σ Re(g0² conj(g1²)) / Σ |g0|² |g1|²``
  for complex gradients ``g = gx + i·gy`` after a σ = 1 px Gaussian: 1 when every edge is parallel,
  0 for unrelated images, insensitive to contrast inversion (SAR vs optical, red vs NIR);
- ``gradient``: NCC of gradient magnitudes.

Conventions: arrays are (H, W), pixel (0, 0) of a window is work pixel ``origin`` = (col, row);
``T`` maps reference work pixels to moving work pixels.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["image_similarity", "similarity_kind", "similarity_change"]


# --------------------------------------------------------------------------------------------------


def _gradients(img: np.ndarray):
    import cv2

    sm = cv2.GaussianBlur(img, (0, 0), 1.0)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)
    return gx, gy


def image_similarity(a: np.ndarray, b: np.ndarray, valid: np.ndarray, kind: str) -> float | None:
    """Similarity of two (H, W) float images over ``valid`` pixels.

    ``ncc``: normalised cross-correlation of intensities; ``gradient``: NCC of gradient magnitudes;
    ``orientation``: ``Σ Re(g_a² conj(g_b²)) / Σ |g_a|² |g_b|²`` (1 = all edges parallel, 0 = unrelated,
    insensitive to contrast inversion). Pixels next to invalid ones are left out of the gradients.
    """
    import cv2

    valid = np.asarray(valid, bool)
    if valid.sum() < 64:
        return None
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    if kind == "ncc":
        x, y = a[valid].astype(np.float64), b[valid].astype(np.float64)
        x -= x.mean()
        y -= y.mean()
        den = math.sqrt((x * x).sum() * (y * y).sum())
        return float((x * y).sum() / den) if den > 0 else None
    inner = cv2.erode(valid.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    if inner.sum() < 64:
        return None
    ma, mb = float(a[valid].mean()), float(b[valid].mean())
    ax, ay = _gradients(np.where(valid, a, ma).astype(np.float32))
    bx, by = _gradients(np.where(valid, b, mb).astype(np.float32))
    if kind == "gradient":
        return image_similarity(np.hypot(ax, ay), np.hypot(bx, by), inner, "ncc")
    ga = (ax + 1j * ay)[inner].astype(np.complex128)
    gb = (bx + 1j * by)[inner].astype(np.complex128)
    den = float((np.abs(ga) ** 2 * np.abs(gb) ** 2).sum())
    return float(np.real(ga ** 2 * np.conj(gb ** 2)).sum() / den) if den > 0 else None


def similarity_kind(modalities: Sequence[str], requested: str = "auto") -> str:
    if requested != "auto":
        return requested
    a, b = (tuple(modalities) + ("optical", "optical"))[:2]
    return "ncc" if a == b else "orientation"


def similarity_change(mov_img, mov_valid, mov_origin, ref_img, ref_valid, ref_origin, T,
                      modalities=("optical", "optical"), kind: str = "auto") -> dict | None:
    """Similarity of the reference tile with the moving image before (identity) and after ``T``.

    mov_img/mov_valid: a moving window on the work grid whose pixel (0, 0) is work pixel
    ``mov_origin`` (col, row); it should extend beyond the reference window by the correction.
    ref_img/ref_valid: the reference window, origin ``ref_origin``. Both images are normalised with
    their modality (:func:`ufm_coreg.modalities.normalize`). Returns ``{"kind", "before", "after",
    "gain", "n_px", "mean_correction_px"}`` or None when too few pixels are valid both ways.
    """
    import cv2

    from ..modalities import normalize

    kind = similarity_kind(modalities, kind)
    m0, m1 = (tuple(modalities) + ("optical", "optical"))[:2]
    mv = np.asarray(mov_valid, bool)
    rv = np.asarray(ref_valid, bool)
    mn = normalize(mov_img, m0, mv)
    rn = normalize(ref_img, m1, rv)
    h, w = rn.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64) + ref_origin[0], np.arange(h, dtype=np.float64) + ref_origin[1])
    p = np.stack([gx.ravel(), gy.ravel()], 1)
    sims, valids = {}, {}
    # T on a lattice every 8 px, interpolated bilinearly (a smooth T; a TPS per pixel costs seconds)
    ly = np.unique(np.r_[np.arange(0, h, 8), h - 1]).astype(np.float64)
    lx = np.unique(np.r_[np.arange(0, w, 8), w - 1]).astype(np.float64)
    qx, qy = np.meshgrid(lx + ref_origin[0], ly + ref_origin[1])
    q = np.stack([qx.ravel(), qy.ravel()], 1)
    dq = (T(q) - q).reshape(len(ly), len(lx), 2)
    from scipy.interpolate import RegularGridInterpolator

    disp = np.empty((h * w, 2))
    for k in range(2):
        interp = RegularGridInterpolator((ly, lx), dq[..., k], method="linear")
        disp[:, k] = interp(np.stack([gy.ravel() - ref_origin[1], gx.ravel() - ref_origin[0]], 1))
    tp = p + disp
    for name, xy in (("before", p), ("after", tp)):
        mx = (xy[:, 0] - mov_origin[0]).reshape(h, w).astype(np.float32)
        my = (xy[:, 1] - mov_origin[1]).reshape(h, w).astype(np.float32)
        samp = cv2.remap(mn, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        sv = cv2.remap(mv.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=0) > 0.999
        sims[name] = samp
        valids[name] = sv
    both = rv & valids["before"] & valids["after"]
    before = image_similarity(sims["before"], rn, both, kind)
    after = image_similarity(sims["after"], rn, both, kind)
    if before is None or after is None:
        return None
    corr = np.hypot(*(tp - p).T)
    return {"kind": kind, "before": before, "after": after, "gain": after - before, "n_px": int(both.sum()),
            "mean_correction_px": float(corr.mean())}
