"""Image similarity before and after a warp, the verdict's check that a correction helps.

On a few tiles the reference window is compared with the moving image sampled at the identity
("before") and at ``T`` ("after"), both normalised with their modality
(:func:`ufm_coreg.modalities.normalize`):

- same modality: NCC of the intensities (``ncc``);
- otherwise: gradient-orientation agreement (``orientation``), ``Σ Re(g0² conj(g1²)) / Σ |g0|² |g1|²``
  for complex gradients ``g = gx + i·gy`` after a σ = 1 px Gaussian: 1 when every edge is parallel,
  0 for unrelated images, insensitive to contrast inversion (SAR vs optical, red vs NIR);
- ``gradient``: NCC of gradient magnitudes.

The content check of the verdict (:func:`window_peaks`, :func:`warp_peak`): on windows of the same
tiles, the orientation similarity of the warp moved by every integer offset around it (FFT
cross-correlations), to find windows whose content is aligned somewhere other than the warp. The
windows have a ground size (:func:`content_window_px`): 128² pixels of the coarser raster, so a
work grid coarser than the rasters does not merge the ground and the clouds above it into one window.

Conventions: arrays are (H, W), pixel (0, 0) of a window is work pixel ``origin`` = (col, row);
``T`` maps reference work pixels to moving work pixels.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["image_similarity", "similarity_kind", "similarity_change", "warp_peak", "window_peaks", "gradients",
           "content_window_px"]

#: side of the content check's windows, in pixels of the coarser raster (the default work grid)
CONTENT_WINDOW_PX = 128
#: the smallest window side in work pixels (a coarse work grid): below it a window holds too few edges
MIN_CONTENT_WINDOW_PX = 32


def content_window_px(work_res: float | None = None, native_res: float | None = None) -> int:
    """Side of the content check's windows in work pixels: :data:`CONTENT_WINDOW_PX` pixels of the
    coarser raster (``native_res``, ground units per pixel), so the same ground on any work grid
    coarser than the rasters (``work_res``), at least :data:`MIN_CONTENT_WINDOW_PX` work pixels; on
    the default grid, or one finer than the rasters, :data:`CONTENT_WINDOW_PX` work pixels."""
    if not work_res or not native_res or not (math.isfinite(work_res) and math.isfinite(native_res)):
        return CONTENT_WINDOW_PX
    ratio = min(1.0, float(native_res) / float(work_res))
    return int(max(MIN_CONTENT_WINDOW_PX, round(CONTENT_WINDOW_PX * ratio)))


# --------------------------------------------------------------------------------------------------


def gradients(img: np.ndarray):
    """(gx, gy): Sobel gradients of ``img`` after a σ = 1 px Gaussian."""
    import cv2

    sm = cv2.GaussianBlur(img, (0, 0), 1.0)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)
    return gx, gy


def _inner(valid: np.ndarray) -> np.ndarray:
    """The valid pixels whose 7×7 neighbourhood is valid (gradients there ignore the fill)."""
    import cv2

    return cv2.erode(valid.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0


def _filled_gradients(img: np.ndarray, valid: np.ndarray):
    """Gradients of ``img`` with its invalid pixels filled by the valid mean (0 when none is valid)."""
    fill = float(img[valid].mean()) if valid.any() else 0.0
    return gradients(np.where(valid, img, fill).astype(np.float32))


def image_similarity(a: np.ndarray, b: np.ndarray, valid: np.ndarray, kind: str) -> float | None:
    """Similarity of two (H, W) float images over ``valid`` pixels.

    ``ncc``: normalised cross-correlation of intensities; ``gradient``: NCC of gradient magnitudes;
    ``orientation``: ``Σ Re(g_a² conj(g_b²)) / Σ |g_a|² |g_b|²`` (1 = all edges parallel, 0 = unrelated,
    insensitive to contrast inversion). Pixels next to invalid ones are left out of the gradients.
    """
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
    inner = _inner(valid)
    if inner.sum() < 64:
        return None
    ax, ay = _filled_gradients(a, valid)
    bx, by = _filled_gradients(b, valid)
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
                      modalities=("optical", "optical"), kind: str = "auto", search_px: int = 0,
                      window_px: int = CONTENT_WINDOW_PX) -> dict | None:
    """Similarity of the reference tile with the moving image before (identity) and after ``T``.

    mov_img/mov_valid: a moving window on the work grid whose pixel (0, 0) is work pixel
    ``mov_origin`` (col, row); it should extend beyond the reference window by the correction (and
    by ``search_px`` more for the search). ref_img/ref_valid: the reference window, origin
    ``ref_origin``. Both images are normalised with their modality
    (:func:`ufm_coreg.modalities.normalize`). Returns ``{"kind", "before", "after", "gain", "n_px",
    "mean_correction_px"}`` or None when too few pixels are valid both ways; with ``search_px`` > 0
    also ``"windows"``, :func:`window_peaks` of the warped tile on windows of about ``window_px``²
    (the content check of the verdict; :func:`content_window_px`).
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
    out = {"kind": kind, "before": before, "after": after, "gain": after - before, "n_px": int(both.sum()),
           "mean_correction_px": float(corr.mean())}
    if search_px and search_px > 0:
        out["windows"] = window_peaks(mn, mv, mov_origin, rn, rv, ref_origin, T, int(search_px), size=int(window_px))
    return out


def window_peaks(mov_norm, mov_valid, mov_origin, ref_norm, ref_valid, ref_origin, T, search_px: int,
                 size: int = CONTENT_WINDOW_PX, min_valid: float = 0.5) -> list:
    """:func:`warp_peak` on the windows of a regular grid of about ``size``² px over the reference
    tile (those with at least ``min_valid`` valid reference pixels): in a small window ``T`` is close
    to a translation, so ``T + δ`` spans the local alternatives to the warp, and a warp that is right
    in one part of the tile and wrong in another is seen in each. Each item adds ``"window"``
    ``[col, row, width, height]`` (work px)."""
    rv = np.asarray(ref_valid, bool)
    h, w = rv.shape
    ny, nx = max(1, int(round(h / size))), max(1, int(round(w / size)))
    ys = np.linspace(0, h, ny + 1).round().astype(int)
    xs = np.linspace(0, w, nx + 1).round().astype(int)
    out = []
    for i in range(ny):
        for j in range(nx):
            r0, r1, c0, c1 = ys[i], ys[i + 1], xs[j], xs[j + 1]
            if rv[r0:r1, c0:c1].mean() < min_valid:
                continue
            pk = warp_peak(mov_norm, mov_valid, mov_origin, ref_norm[r0:r1, c0:c1], rv[r0:r1, c0:c1],
                           (ref_origin[0] + c0, ref_origin[1] + r0), T, search_px)
            if pk is not None:
                pk["window"] = [int(ref_origin[0] + c0), int(ref_origin[1] + r0), int(c1 - c0), int(r1 - r0)]
                out.append(pk)
    return out


def _orientation_terms(img: np.ndarray, valid: np.ndarray):
    """``(g² · inner, |g|² · inner, inner)`` of :func:`image_similarity`'s orientation measure: the
    complex gradient squared and its energy, zero outside the valid pixels eroded by 3 px."""
    valid = np.asarray(valid, bool)
    inner = _inner(valid)
    gx, gy = _filled_gradients(img, valid)
    g = (gx.astype(np.float64) + 1j * gy.astype(np.float64)) * inner
    return g * g, np.abs(g) ** 2, inner.astype(np.float64)


def _correlate_valid(big: np.ndarray, small: np.ndarray) -> np.ndarray:
    """``out[i, j] = Σ_uv big[i + u, j + v] · conj(small[u, v])`` for every placement of ``small``
    inside ``big`` (FFT cross-correlation on a padded grid, so the valid placements never wrap;
    scipy.fft rather than scipy.signal, whose import alone costs about a second)."""
    import scipy.fft

    H, W = big.shape
    h, w = small.shape
    shape = (scipy.fft.next_fast_len(H), scipy.fft.next_fast_len(W))
    F = scipy.fft.fft2(big, s=shape)
    G = scipy.fft.fft2(small, s=shape)
    out = scipy.fft.ifft2(F * np.conj(G))[: H - h + 1, : W - w + 1]
    return out if np.iscomplexobj(big) or np.iscomplexobj(small) else out.real


def warp_peak(mov_norm, mov_valid, mov_origin, ref_norm, ref_valid, ref_origin, T, search_px: int) -> dict | None:
    """Is ``T`` where the image content agrees best, near it? An independent check of the GCPs.

    The moving image (already normalised) is sampled at ``T(p + δ)`` for every reference pixel
    ``p`` of the window and every integer offset ``δ`` with ``|δx|, |δy| ≤ search_px``, and the
    gradient-orientation similarity of :func:`image_similarity` (contrast-invariant, so valid for
    any pair of modalities) is computed for every ``δ`` at once (FFT cross-correlations of ``g²``
    and ``|g|²``, each side's invalid pixels left out). ``δ = 0`` is the warp itself. A warp that
    follows the ground has its similarity peak at ``δ ≈ 0``; one whose GCPs followed something else
    (cloud texture, a repeated pattern, wrong matches that agree with each other) leaves the
    ground's peak at the offset that corrects it.

    The moving window must cover ``T`` of the reference window grown by ``search_px``. Returns
    ``{"search_px", "at_warp" (δ = 0), "best", "offset_px" [dx, dy] (of the best), "distance_px",
    "peak_z", "on_border", "n_px"}``: ``peak_z`` = (best − median) / (1.4826 · MAD) over all offsets,
    how far the peak stands out of the surface (a window without common structure, or with one
    straight edge, has none); ``on_border``: the best offset lies on the edge of the search, not a
    located peak. Offsets whose overlap of valid pixels is below half that of ``δ = 0`` are not
    candidates. None when too few pixels are valid.
    """
    import cv2

    R = int(search_px)
    h, w = ref_norm.shape
    H, W = h + 2 * R, w + 2 * R
    ox, oy = ref_origin[0] - R, ref_origin[1] - R
    # T on a lattice every 8 px over the grown window, interpolated bilinearly (as above)
    ly = np.unique(np.r_[np.arange(0, H, 8), H - 1]).astype(np.float64)
    lx = np.unique(np.r_[np.arange(0, W, 8), W - 1]).astype(np.float64)
    qx, qy = np.meshgrid(lx + ox, ly + oy)
    q = np.stack([qx.ravel(), qy.ravel()], 1)
    tq = T(q).reshape(len(ly), len(lx), 2)
    from scipy.interpolate import RegularGridInterpolator

    gy, gx = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = np.stack([gy.ravel(), gx.ravel()], 1)
    mx = RegularGridInterpolator((ly, lx), tq[..., 0] - mov_origin[0])(pts).reshape(H, W).astype(np.float32)
    my = RegularGridInterpolator((ly, lx), tq[..., 1] - mov_origin[1])(pts).reshape(H, W).astype(np.float32)
    warped = cv2.remap(np.asarray(mov_norm, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=0)
    wv = cv2.remap(np.asarray(mov_valid, bool).astype(np.float32), mx, my, cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0.999
    rv = np.asarray(ref_valid, bool)
    if wv.sum() < 64 or rv.sum() < 64:
        return None
    a2, ae, am = _orientation_terms(warped, wv)
    b2, be, bm = _orientation_terms(np.asarray(ref_norm, np.float32), rv)
    num = _correlate_valid(a2, b2).real
    den = _correlate_valid(ae, be).real
    cnt = _correlate_valid(am, bm).real
    n0 = float(cnt[R, R])
    if n0 < 64 or den[R, R] <= 0:
        return None
    ok = (cnt >= 0.5 * n0) & (den > 1e-12 * max(float(den.max()), 1e-30))
    sim = np.where(ok, num / np.where(ok, den, 1.0), -np.inf)
    i, j = np.unravel_index(int(np.argmax(sim)), sim.shape)
    off = [float(j - R), float(i - R)]
    fin = sim[np.isfinite(sim)]
    med = float(np.median(fin))
    spread = 1.4826 * float(np.median(np.abs(fin - med)))
    return {"search_px": R, "at_warp": float(sim[R, R]), "best": float(sim[i, j]), "offset_px": off,
            "distance_px": float(np.hypot(*off)), "peak_z": float((sim[i, j] - med) / max(spread, 1e-9)),
            "on_border": bool(max(abs(off[0]), abs(off[1])) >= R), "n_px": int(n0)}
