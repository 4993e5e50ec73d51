"""The engine's classical matcher: coarse global + local patch correlation, sub-pixel, band-robust.

Algorithm for one pair of tiles of the same size on the same work grid (``image0`` = moving,
``image1`` = reference):

1. **Normalise** each tile with :func:`ufm_coreg.modalities.normalize`; NaN/inf and ``mask`` False are
   invalid, filled with the valid mean before filtering; afterwards the representation is zero
   within 3σ of them and rises to full weight over a 2-px raised cosine (a hard edge would ring in
   the Fourier re-cut).
2. **Represent** each tile by its complex gradient field ``gx + i·gy`` after a Gaussian (σ = 1 px)
   (``representation="gradient"``, default). Contrast inversion between bands turns the correlation
   peak negative, so peaks of either sign are accepted (``allow_inversion``) and the moving patch is
   flipped. Alternatives: ``"intensity"``, ``"gradmag"`` and ``"orientation"`` (doubled-angle
   gradients, sign invariant but non-linear: it biased same-band estimates by ~0.02 px).
3. **Coarse global shift**: phase correlation of the whole Tukey-windowed tiles, the peak searched
   within ``max_shift`` px, so shifts larger than a patch can see are handled.
4. **Local patches** on a regular grid (``patch_size`` 64, ``step`` 32): the moving patch is cut at
   the patch + the global integer shift; both are mean-removed and Hann-windowed. Stage 1: the
   integer peak of their phase correlation within ``search_radius`` (plus a parabolic vertex).
   Stage 2 (``weighting="coherence"``): the magnitude-squared coherence γ²(k) of the stage-1-aligned
   cross spectra, pooled over the tile's patches, gives the maximum-likelihood frequency weighting
   γ²/(1-γ²) of generalised cross-correlation (Hannan-Thomson): phase-only where the two images
   agree, silent at frequencies that noise, blur or the band difference dominate; the integer peak
   is searched again with it. Plain phase correlation (``weighting="phase"``) failed on noisy,
   slightly blurred tiles (per-patch errors ~1 px at 3 % noise) where this stays at ~0.1 px.
5. **Sub-pixel**: the moving patch is re-cut at the sub-pixel position by a *Fourier* shift (a
   bicubic re-cut adds its own ~0.04 px phase error), windowed again (removing the window's pull
   towards zero shift), and the residual is the maximum of the weighted band-limited
   (Fourier-interpolated) correlation surface, found by Newton steps on its analytic gradient and
   Hessian. Whitening is regularised (``whiten_floor`` = 0.1 × the mean spectral magnitude), which
   keeps smooth, nearly band-limited tiles at ~0.002 px instead of ~0.03 px.
   **Masks**: a mask sits on its own image's pixel grid, so when the content moves by a fraction of
   a pixel the mask edges move by whole pixels, and a patch whose support ends at a mask edge was
   pulled towards the integer displacement (0.18 px bias, 0.26 px RMS per patch on synthetic tiles
   with 10 % masked; 0.17 px fitted-shift error on Landsat-8 B4 with its BQA cloud mask). Patches
   touching a mask are therefore refined with one window *common* to both patches (Hann × a ramp
   inside the intersection of both full-weight regions, the moving one cut at the current
   displacement), which only pulls towards the current estimate, and iterate the re-cut until the
   residual vanishes (``masked_iterations``); now 0.002 px bias, 0.007 px RMS, 0.002 px on B4/BQA.
   A patch whose common window keeps < 10 % of the Hann energy is dropped.
6. **Confidence** = windowed NCC of the aligned representations × peak distinctiveness
   (1 - second peak / first peak); unrelated or featureless tiles score ≤ 0.11 in our runs, good
   same-band matches ~0.9, band-to-band ~0.6-0.9. Both use the aligned, interpolated surface, so they
   do not depend on the sub-pixel phase of the displacement. **sigma2** = the translation variance of a
   least-squares fit of the aligned patches (residual variance × inverse structure tensor × the
   correlation area of the smoothed representation), clipped to [1e-4, 100] px²; on same-band tiles
   with added noise its mean tracks the observed squared error within a factor of ~2.

Measured on real 512² tiles (Landsat-8 B4/B5/B6, Sentinel-2 B05/B8A/B11, Landsat-7 RGB) with an
exact (Fourier) sub-pixel shift: same-band per-patch error ≤ 0.005 px (robust std), band-to-band
0.02–0.2 px; fitted shift/affine/poly2 transforms ≤ 0.04 px RMSE at independent check points.
Phase correlation of gradients beat plain correlation, half whitening, intensity and orientation
images on the band-to-band pairs. tests/geo/test_classical.py holds the acceptance checks.

Output: one match per retained patch; ``keypoints1`` = patch centre in the reference tile,
``keypoints0`` = centre + estimated displacement in the moving tile (x = column, y = row, 0-based
pixel centres), so ``keypoints0 - keypoints1`` is the displacement of the moving content.
Deterministic (no randomness).
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from ..errors import ConfigError
from ..modalities import normalize
from .base import MatchResult, PerPairBatch, drop_invalid, lattice_starts, same_grid_masks

log = logging.getLogger(__name__)

__all__ = ["ClassicalMatcher", "global_shift", "REPRESENTATIONS"]

REPRESENTATIONS = ("orientation", "gradient", "gradmag", "intensity")
_RECUT_MARGIN = 8
#: width (px) of the raised-cosine ramps at mask boundaries (representation and common windows)
_TAPER_PX = 2.0
_COMMON_TAPER_PX = 2.0
#: erosion (px) of the moving full-weight mask before it is cut at the rounded displacement
_COMMON_ERODE = 1
#: the representation depends on the invalid pixels' fill within ``_MARGIN_SIGMAS × sigma`` px of them
_MARGIN_SIGMAS = 3.0
_MARGIN_PX = 0
#: a masked patch is dropped when its common window keeps less than this share of the Hann energy
_MIN_WINDOW_ENERGY = 0.1
#: fewest patches for a coherence estimate (fewer: plain phase correlation)
_MIN_COHERENCE_PATCHES = 12


# --------------------------------------------------------------------------------------------------
# preprocessing
# --------------------------------------------------------------------------------------------------


def _represent(img: np.ndarray, valid: np.ndarray, kind: str, sigma: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Representation image (float32, or complex64 for gradient kinds) and its full-weight mask.

    Invalid pixels are filled with the valid mean before filtering. Where the filtered values depend
    on that fill (within ``margin`` = 3σ + 2 px of an invalid pixel) the representation is zero, and
    it rises to full weight over a raised-cosine ramp of ``_TAPER_PX`` (a hard zero edge would ring
    when the patch is re-cut by a Fourier shift). Returns ``(rep, full)``: ``full`` (H, W) bool marks
    the pixels at full weight, None when the whole tile is valid.
    """
    import cv2

    img = img.astype(np.float32, copy=True)
    all_valid = bool(valid.all())
    if not all_valid:
        img[~valid] = float(img[valid].mean()) if valid.any() else 0.0
    b = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img
    if kind == "intensity":
        rep = b
    else:
        gx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        if kind == "gradmag":
            rep = np.sqrt(gx * gx + gy * gy)
        else:
            z = gx + 1j * gy
            if kind == "orientation":
                mag = np.abs(z)
                z = z * z / (mag + 1e-3 * float(mag.mean()) + 1e-12)
            rep = z.astype(np.complex64)
    if all_valid:
        return rep, None
    margin = int(np.ceil(_MARGIN_SIGMAS * sigma)) + _MARGIN_PX
    k = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    core = cv2.erode(valid.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=1)
    ramp = _raised_cosine(_distance(core > 0), _TAPER_PX)
    return (rep * ramp).astype(rep.dtype, copy=False), ramp >= 1.0


def _distance(support: np.ndarray) -> np.ndarray:
    """(H, W) float32 Euclidean distance of every pixel to the nearest pixel outside ``support``
    (bool); image edges are not boundaries (a support without holes gives large distances)."""
    import cv2

    sup = np.ascontiguousarray(support, dtype=np.uint8)
    if sup.all():
        return np.full(sup.shape, 1e6, np.float32)
    return cv2.distanceTransform(sup, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _raised_cosine(dist: np.ndarray, width: float) -> np.ndarray:
    """Weight of a pixel at ``dist`` px from the edge of its support: 0 at ≤ 0.5 px, rising as a
    raised cosine to 1 at ``width + 0.5`` px."""
    x = np.clip((dist - 0.5) / max(width, 1e-6), 0.0, 1.0)
    return (0.5 - 0.5 * np.cos(np.pi * x)).astype(np.float32)


def _hann(n: int) -> np.ndarray:
    return (0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(n) + 0.5) / n)).astype(np.float64)


def _tukey(n: int, alpha: float = 0.25) -> np.ndarray:
    x = (np.arange(n) + 0.5) / n
    w = np.ones(n)
    edge = alpha / 2
    lo, hi = x < edge, x > 1 - edge
    w[lo] = 0.5 * (1 - np.cos(np.pi * x[lo] / edge))
    w[hi] = 0.5 * (1 - np.cos(np.pi * (1 - x[hi]) / edge))
    return w


def _fft2(x: np.ndarray) -> np.ndarray:
    """Batched 2-D FFT over the last two axes in single precision (scipy.fft: ~4× numpy's speed)."""
    import scipy.fft

    return scipy.fft.fft2(x.astype(np.complex64, copy=False), axes=(-2, -1))


def _ifft2(x: np.ndarray) -> np.ndarray:
    import scipy.fft

    return scipy.fft.ifft2(x.astype(np.complex64, copy=False), axes=(-2, -1))


def _freqs(n: int) -> np.ndarray:
    """Signed integer frequencies of an n-point DFT, Nyquist (even n) zeroed later."""
    return np.fft.fftfreq(n) * n


# --------------------------------------------------------------------------------------------------
# correlation core (batched)
# --------------------------------------------------------------------------------------------------


def _prep(patches: np.ndarray, win: np.ndarray) -> np.ndarray:
    """Remove the windowed mean, apply the window: ``win`` (H, W) for all patches or (N, H, W)."""
    win = win.astype(np.float32, copy=False)
    if win.ndim == 2:
        # one pass, no temporary; einsum (not BLAS gemv, which upcasts and threads badly here)
        mean = np.einsum("...ij,ij->...", patches, win) / win.sum()
    else:
        mean = np.einsum("nij,nij->n", patches, win) / np.maximum(win.sum(axis=(1, 2)), 1e-12)
    out = patches * win
    out -= mean[..., None, None] * win
    return out


def _cross_power(
    fm: np.ndarray, fr: np.ndarray | None, whiten: float, floor: float = 1e-6, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Raw cross spectrum ``X = FM·conj(FR)`` and its weighted version ``W · X / (|X| + f)^whiten``.

    ``f = floor × mean|X|`` per patch: a small floor gives phase-only correlation, a larger one
    (regularised whitening) stops weak frequencies from being amplified. ``weights`` (H, W) are real
    frequency weights (see :func:`_coherence_weights`). With ``fr`` None, ``fm`` already is ``X``.
    """
    x = fm if fr is None else fm * np.conj(fr)
    if whiten > 0:
        mag = np.abs(x)
        floor = max(floor, 1e-6) * mag.mean(axis=(-2, -1), keepdims=True) + 1e-30
        mag += floor
        if whiten == 0.5:
            np.sqrt(mag, out=mag)
        elif whiten != 1:
            mag **= whiten
        scale = np.reciprocal(mag, out=mag)
        if weights is not None:
            scale *= weights
        xw = x * scale
    else:
        xw = x if weights is None else x * weights
    return x, xw


def _ramp(d: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(N, H, W) phase ramps ``exp(2πi k·d)`` (separable) that shift correlation surfaces by ``-d``."""
    h, w = shape
    ey = np.exp(2j * np.pi * np.fft.fftfreq(h)[None, :] * d[:, 1, None]).astype(np.complex64)
    ex = np.exp(2j * np.pi * np.fft.fftfreq(w)[None, :] * d[:, 0, None]).astype(np.complex64)
    return ey[:, :, None] * ex[:, None, :]


def _coherence_weights(x_aligned: np.ndarray, fm: np.ndarray, fr: np.ndarray) -> np.ndarray:
    """ML frequency weights ``γ²/(1-γ²)`` from the magnitude-squared coherence of aligned patches.

    x_aligned: (N, H, W) cross spectra with each patch's displacement removed; fm, fr: the patches'
    spectra. γ²(k) = |Σ X|² / (Σ|FM|² Σ|FR|²), pooled over the patches and smoothed over 3×3
    neighbouring frequencies; the weights are normalised to a maximum of 1.
    """
    def box(a):
        out = a.copy()
        for ax in (0, 1):
            out = out + np.roll(out, 1, axis=ax) + np.roll(out, -1, axis=ax)
        return out

    cross = x_aligned.sum(axis=0)
    pm = (np.abs(fm) ** 2).sum(axis=0).astype(np.float64)
    pr = (np.abs(fr) ** 2).sum(axis=0).astype(np.float64)
    cr = box(cross.real.astype(np.float64))
    ci = box(cross.imag.astype(np.float64))
    g2 = (cr * cr + ci * ci) / np.maximum(box(pm) * box(pr), 1e-30)
    g2 = np.clip(g2, 0.0, 0.98)
    w = g2 / (1.0 - g2)
    return (w / max(float(w.max()), 1e-30)).astype(np.float32)


def _zero_nyquist(x: np.ndarray) -> np.ndarray:
    """Zero the Nyquist row/column (even sizes): their phase is ambiguous for a sub-pixel shift."""
    h, w = x.shape[-2:]
    if h % 2 == 0:
        x[..., h // 2, :] = 0
    if w % 2 == 0:
        x[..., :, w // 2] = 0
    return x


def _integer_peak(
    xw: np.ndarray, radius: int, signed: bool = False, refine: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Integer peak of Re IFFT(xw) within ``radius`` of zero shift.

    With ``signed`` the strongest peak of either sign is taken (contrast inversion between bands
    turns the correlation peak negative). Returns shifts (N, 2) as (dx, dy), the peak magnitude (N,),
    the best value of the same sign outside a 2-px neighbourhood of the peak (N,), and the sign (N,).
    ``refine`` adds a 3-point parabolic sub-pixel offset to the shifts (a starting value only).
    """
    c = _ifft2(xw).real
    h, w = c.shape[-2:]
    r = int(max(1, min(radius, h // 2 - 3, w // 2 - 3)))
    iy = np.arange(-r, r + 1) % h
    ix = np.arange(-r, r + 1) % w
    sub = c[:, iy][:, :, ix]  # (N, 2r+1, 2r+1)
    n = len(sub)
    flat = sub.reshape(n, -1)
    sign = np.ones(n)
    if signed:
        sign = np.where(flat.max(axis=1) >= -flat.min(axis=1), 1.0, -1.0)
        flat = flat * sign[:, None]
        sub = flat.reshape(sub.shape)
    k = flat.argmax(axis=1)
    py, px = np.divmod(k, 2 * r + 1)
    best = flat[np.arange(n), k]
    yy, xx = np.mgrid[0 : 2 * r + 1, 0 : 2 * r + 1]
    near = (np.abs(yy[None] - py[:, None, None]) <= 2) & (np.abs(xx[None] - px[:, None, None]) <= 2)
    second = np.where(near, -np.inf, sub).reshape(n, -1).max(axis=1)
    second = np.where(np.isfinite(second), np.maximum(second, 0.0), 0.0)
    shifts = np.stack([px - r, py - r], axis=1).astype(np.float64)
    if refine:
        # 3-point parabolic vertex in x and y (the surface is circular, so neighbours always exist)
        ar = np.arange(n)
        cy, cx = (py - r) % h, (px - r) % w
        c0 = c[ar, cy, cx] * sign
        for axis, (m1, p1) in enumerate(
            (
                (c[ar, cy, (cx - 1) % w], c[ar, cy, (cx + 1) % w]),
                (c[ar, (cy - 1) % h, cx], c[ar, (cy + 1) % h, cx]),
            )
        ):
            m1, p1 = m1 * sign, p1 * sign
            den = m1 - 2 * c0 + p1
            off = np.where(den < 0, 0.5 * (m1 - p1) / np.where(den < 0, den, -1.0), 0.0)
            shifts[:, axis] += np.clip(off, -0.5, 0.5)
    return shifts, best, second, sign


def _surface_newton(
    x: np.ndarray, start: np.ndarray, iterations: int = 6, max_dev: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximise the band-limited surface ``f(δ) = Re (1/HW) Σ_k X_k exp(2πi k·δ)`` near ``start``.

    x: (N, H, W) cross spectrum (Nyquist zeroed); start: (N, 2) (dx, dy) integer peak. The sums are
    separable, so each Newton step costs three batched matrix-vector products.
    Returns δ (N, 2), f(δ) (N,) and the Hessian (N, 2, 2) of f at δ.
    """
    n, h, w = x.shape
    fy = (2 * np.pi / h) * _freqs(h)
    fx = (2 * np.pi / w) * _freqs(w)
    d = start.astype(np.float64).copy()
    norm = 1.0 / (h * w)
    f = np.zeros(n)
    hess = np.zeros((n, 2, 2))
    for it in range(iterations + 1):
        ex = np.exp(1j * fx[None, :] * d[:, 0, None])  # (N, W)
        ey = np.exp(1j * fy[None, :] * d[:, 1, None])  # (N, H)
        ex3 = np.stack([ex, ex * fx, ex * fx * fx], axis=2).astype(x.dtype)  # (N, W, 3)
        b = np.matmul(x, ex3)  # (N, H, 3)
        b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
        s0 = (ey * b0).sum(1)
        f = s0.real * norm
        gx = -(ey * b1).sum(1).imag * norm
        gy = -(ey * fy * b0).sum(1).imag * norm
        hxx = -(ey * b2).sum(1).real * norm
        hyy = -(ey * fy * fy * b0).sum(1).real * norm
        hxy = -(ey * fy * b1).sum(1).real * norm
        hess = np.stack([np.stack([hxx, hxy], -1), np.stack([hxy, hyy], -1)], -2)
        if it == iterations:
            break
        det = hxx * hyy - hxy * hxy
        concave = (hxx < 0) & (det > 0)
        sd = np.where(concave, det, 1.0)
        step = np.stack(
            [
                np.where(concave, -(hyy * gx - hxy * gy) / sd, 0.0),
                np.where(concave, -(-hxy * gx + hxx * gy) / sd, 0.0),
            ],
            axis=1,
        )
        # not concave here: a small gradient-ascent step towards the peak
        gnorm = np.hypot(gx, gy) + 1e-30
        ga = 0.25 * np.stack([gx, gy], 1) / gnorm[:, None]
        step = np.where(concave[:, None], step, ga)
        step = np.clip(step, -0.5, 0.5)
        d = np.clip(d + step, start - max_dev, start + max_dev)
        if np.abs(step).max(initial=0.0) < 1e-5:
            iterations = it + 1  # one more pass for f and the Hessian at the final δ
    return d, f, hess


def global_shift(
    rep0: np.ndarray, rep1: np.ndarray, max_shift: float, whiten: float = 1.0, signed: bool = False
) -> tuple[np.ndarray, float]:
    """Global displacement (dx, dy) of ``rep0`` (moving) relative to ``rep1`` (reference) and a
    distinctiveness score in [0, 1] (1 - second peak / peak), from whole-tile phase correlation."""
    h, w = rep1.shape
    win = np.outer(_tukey(h, 0.25), _tukey(w, 0.25))
    a = _prep(rep0[None], win)
    b = _prep(rep1[None], win)
    _, xw = _cross_power(_fft2(a), _fft2(b), whiten)
    radius = int(np.ceil(max_shift)) + 1
    shifts, best, second, sign = _integer_peak(xw, radius, signed)
    dist = 1.0 - second[0] / best[0] if best[0] > 0 else 0.0
    d, _, _ = _surface_newton(_zero_nyquist(xw * sign[:, None, None]), shifts, iterations=4)
    return d[0], float(np.clip(dist, 0.0, 1.0))


# --------------------------------------------------------------------------------------------------
# matcher
# --------------------------------------------------------------------------------------------------


class ClassicalMatcher(PerPairBatch):
    """Phase/gradient-orientation correlation matcher with sub-pixel refinement (see module doc).

    Parameters
    ----------
    patch_size: side of the correlation patches (px, even ≥ 16); 64 default (48 and 96 measured
        about as accurate: smaller follows distortions better, larger is more robust).
    step: spacing of patch centres (px); default ``patch_size // 2`` (196 patches per 512² tile).
    max_shift: largest displacement searched by the global estimate (px, capped at half the tile).
    search_radius: local integer search radius around the global shift (px); default patch_size // 4.
    representation: ``gradient`` (default), ``intensity``, ``gradmag`` or ``orientation``.
    sigma: Gaussian pre-smoothing (px) before the gradients.
    whiten: exponent of the cross-power whitening (1 = phase-only correlation, 0 = plain correlation).
    whiten_floor: regularisation of the sub-pixel whitening, × the mean spectral magnitude.
    weighting: ``coherence`` (ML weights from the pooled coherence, default) or ``phase``.
    resample_iterations: Fourier re-cut rounds (0 = surface peak only, biased towards zero shift
        by ~0.005 px; 2 measured no better than 1).
    min_confidence: matches below it are dropped (the engine's filter has its own threshold too).
    min_valid: smallest fraction of valid pixels for a patch in both tiles.
    sigma2_scale: calibration factor of the sigma2 estimate.
    allow_inversion: accept negative correlation peaks (contrast inversion) for linear representations.
    global_whiten: whitening exponent of the whole-tile global estimate.
    masked_iterations: extra Fourier re-cut rounds (at most) for patches that touch a mask, which
        use a window common to both patches (see the module doc); converged patches stop early.
    """

    name = "classical"

    def __init__(
        self,
        patch_size: int = 64,
        step: int | None = None,
        max_shift: float = 16.0,
        search_radius: int | None = None,
        representation: str = "gradient",
        sigma: float = 1.0,
        whiten: float = 1.0,
        resample_iterations: int = 1,
        min_confidence: float = 0.1,
        min_valid: float = 0.9,
        sigma2_scale: float = 1.0,
        allow_inversion: bool = True,
        global_whiten: float = 1.0,
        whiten_floor: float = 0.1,
        weighting: str = "coherence",
        masked_iterations: int = 4,
    ):
        if representation not in REPRESENTATIONS:
            raise ConfigError(
                f"unknown classical representation {representation!r}; use one of {', '.join(REPRESENTATIONS)}"
            )
        patch_size = int(patch_size)
        if patch_size < 16 or patch_size % 2:
            raise ConfigError(f"patch_size must be an even number ≥ 16, got {patch_size}")
        if max_shift < 0:
            raise ConfigError(f"max_shift must be ≥ 0, got {max_shift}")
        self.patch_size = patch_size
        self.step = int(step) if step else patch_size // 2
        if self.step < 1:
            raise ConfigError(f"step must be ≥ 1, got {step}")
        self.max_shift = float(max_shift)
        self.search_radius = int(search_radius) if search_radius else patch_size // 4
        self.representation = representation
        self.sigma = float(sigma)
        self.whiten = float(whiten)
        self.resample_iterations = int(resample_iterations)
        self.min_confidence = float(min_confidence)
        self.min_valid = float(min_valid)
        self.sigma2_scale = float(sigma2_scale)
        self.allow_inversion = bool(allow_inversion)
        self.global_whiten = float(global_whiten)
        self.whiten_floor = float(whiten_floor)
        if weighting not in ("coherence", "phase"):
            raise ConfigError(f"unknown classical weighting {weighting!r}; use 'coherence' or 'phase'")
        self.weighting = weighting
        if int(masked_iterations) < 0:
            raise ConfigError(f"masked_iterations must be ≥ 0, got {masked_iterations}")
        self.masked_iterations = int(masked_iterations)
        # linear representations flip sign under contrast inversion: accept negative peaks
        self._signed = self.allow_inversion and representation in ("gradient", "intensity")
        p = patch_size
        self._win = np.outer(_hann(p), _hann(p))
        self._w2 = float((self._win**2).sum())

    def __repr__(self) -> str:
        return (
            f"ClassicalMatcher(patch_size={self.patch_size}, step={self.step}, max_shift={self.max_shift}, "
            f"representation={self.representation!r})"
        )

    # ---------------------------------------------------------------------------------------------
    def match(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        modalities: Sequence[str] = ("optical", "optical"),
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
    ) -> MatchResult:
        """Match moving ``image0`` to reference ``image1`` (same size, roughly aligned)."""
        t0 = time.perf_counter()
        m0, m1 = (tuple(modalities) + ("optical", "optical"))[:2]
        v0, v1 = same_grid_masks("classical", image0, image1, mask0, mask1)
        h, w = v1.shape
        p = self.patch_size
        if h < p or w < p or v0.mean() < self.min_valid * 0.25 or v1.mean() < self.min_valid * 0.25:
            return MatchResult.empty(reason="tile too small or mostly invalid", seconds=time.perf_counter() - t0)
        n0 = normalize(image0, m0, v0)
        n1 = normalize(image1, m1, v1)
        rep0, full0 = _represent(n0, v0, self.representation, self.sigma)
        rep1, full1 = _represent(n1, v1, self.representation, self.sigma)

        d_glob, g_dist = global_shift(
            rep0, rep1, min(self.max_shift, min(h, w) / 2 - 2), self.global_whiten, self._signed
        )
        off = np.rint(d_glob).astype(int)

        centres, ys, xs = self._grid(h, w, off, v0, v1)
        if not len(centres):
            return MatchResult.empty(
                reason="no patch with enough valid pixels", global_shift=d_glob.tolist(),
                seconds=time.perf_counter() - t0,
            )
        disp, ncc, dist, sig2 = self._local(rep0, rep1, ys, xs, off, full0, full1)
        conf = np.clip(ncc, 0.0, 1.0) * np.clip(dist, 0.0, 1.0)
        kp1 = centres
        kp0 = centres + disp
        ok = np.isfinite(kp0).all(1) & (conf >= self.min_confidence)
        res = MatchResult(
            kp0[ok], kp1[ok], conf[ok], sig2[ok],
            {
                "matcher": "classical",
                "global_shift": [float(d_glob[0]), float(d_glob[1])],
                "global_distinctiveness": g_dist,
                "n_patches": int(len(centres)),
                "support_px": self.patch_size,
                "seconds": 0.0,
            },
        )
        res = drop_invalid(res, v0, v1)
        res.extras["seconds"] = time.perf_counter() - t0
        return res

    # ---------------------------------------------------------------------------------------------
    def _grid(self, h, w, off, v0, v1):
        """Patch top-left corners (ys, xs) in the reference tile with the moving patch inside too."""
        import cv2

        p, s = self.patch_size, self.step

        sy, sx = lattice_starts(h, p, s), lattice_starts(w, p, s)
        if h < p or w < p:
            return np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int)
        ys, xs = np.meshgrid(sy, sx, indexing="ij")
        ys, xs = ys.ravel(), xs.ravel()
        inside = (ys + off[1] >= 0) & (ys + off[1] + p <= h) & (xs + off[0] >= 0) & (xs + off[0] + p <= w)
        ys, xs = ys[inside], xs[inside]
        if not len(ys):
            return np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int)
        # valid fraction in both patches via integral images
        keep = np.ones(len(ys), bool)
        for v, oy, ox in ((v1, 0, 0), (v0, off[1], off[0])):
            ii = cv2.integral(v.astype(np.uint8), sdepth=cv2.CV_32S)
            y0, x0 = ys + oy, xs + ox
            y0c, x0c = np.clip(y0, 0, h - p), np.clip(x0, 0, w - p)
            tot = ii[y0c + p, x0c + p] - ii[y0c, x0c + p] - ii[y0c + p, x0c] + ii[y0c, x0c]
            keep &= tot / (p * p) >= self.min_valid
        ys, xs = ys[keep], xs[keep]
        centres = np.stack([xs + (p - 1) / 2.0, ys + (p - 1) / 2.0], axis=1)
        return centres, ys, xs

    def _cut(self, rep, ys, xs, size=None):
        """Patches of ``size`` (default patch_size) with top-left corners (ys, xs), as block copies.

        ``rep`` is the padded representation (see :meth:`_local`): indices are already shifted.
        """
        q = self.patch_size if size is None else size
        view = np.lib.stride_tricks.sliding_window_view(rep, (q, q))
        return view[ys, xs]

    def _recut(self, rep, ys, xs, d):
        """Moving patches sampled at top-left (xs + d_x, ys + d_y), band-limited (Fourier) shift.

        An integer cut with a margin is shifted by the fractional part with a phase ramp and cropped,
        which, unlike bicubic interpolation, adds no phase error of its own (bicubic re-cutting
        biased same-band estimates by ~0.04 px in our measurements).
        """
        p, m = self.patch_size, _RECUT_MARGIN
        di = np.floor(d).astype(int)
        frac = d - di
        q = p + 2 * m
        big = self._cut(rep, ys + di[:, 1] - m, xs + di[:, 0] - m, q)
        f = _fft2(big)
        _zero_nyquist(f)
        fq = 2 * np.pi * np.fft.fftfreq(q)
        ex = np.exp(1j * fq[None, :] * frac[:, 0, None]).astype(np.complex64)  # (N, Q) along x
        ey = np.exp(1j * fq[None, :] * frac[:, 1, None]).astype(np.complex64)  # (N, Q) along y
        f *= ey[:, :, None]
        f *= ex[:, None, :]
        out = _ifft2(f)[:, m : m + p, m : m + p]
        return out if np.iscomplexobj(rep) else out.real

    def _local(self, rep0, rep1, ys, xs, off, full0=None, full1=None):
        """Per-patch displacement (N, 2), NCC (N,), distinctiveness (N,) and sigma2 (N,).

        ``full0``/``full1``: the representations' full-weight masks (None: all valid). Patches that
        touch a mask are refined with a common window (see :meth:`_common_windows`); those whose
        common window is too small get NaN displacements.
        """
        win = self._win
        # pad once so every cut (search radius + re-cut margin) stays inside: block copies, no clipping
        pad = self.search_radius + _RECUT_MARGIN + 2
        rep0 = np.pad(rep0, pad, mode="edge")
        rep1 = np.pad(rep1, pad, mode="edge")
        edge0 = None if full0 is None else _distance(np.pad(full0, pad, mode="edge"))
        edge1 = None if full1 is None else _distance(np.pad(full1, pad, mode="edge"))
        ys, xs = ys + pad, xs + pad
        ym, xm = ys + off[1], xs + off[0]
        n = len(ys)
        rw = _prep(self._cut(rep1, ys, xs), win)
        fr = _fft2(rw)
        fm0 = _fft2(_prep(self._cut(rep0, ym, xm), win))
        x0, xw = _cross_power(fm0, fr, self.whiten)
        # stage 1: phase correlation, integer peak + parabolic vertex
        d, best, second, sign = _integer_peak(xw, self.search_radius, self._signed, refine=True)
        weights = None
        if self.weighting == "coherence" and n >= _MIN_COHERENCE_PATCHES:
            # stage 2: coherence of the aligned cross spectra, pooled over the tile's patches, gives the
            # maximum-likelihood frequency weighting γ²/(1-γ²) (generalised cross-correlation):
            # phase-only where the bands agree, silent where noise or the modality difference rules.
            # Aligning = removing each patch's stage-1 phase ramp (no re-cut needed for an estimate).
            dist1 = np.where(best > 0, 1.0 - second / np.where(best > 0, best, 1.0), 0.0)
            use = dist1 >= np.median(dist1)
            weights = _coherence_weights(x0[use] * _ramp(-d[use], x0.shape[-2:]) * sign[use, None, None],
                                         fm0[use], fr[use])
            _, xw = _cross_power(x0, None, self.whiten, self.whiten_floor, weights)
            d, best, second, sign = _integer_peak(xw, self.search_radius, self._signed, refine=True)
        sgn = sign.astype(np.float32)[:, None, None]
        peak = best
        w2 = self._w2
        masked = np.zeros(n, bool)
        if edge0 is not None or edge1 is not None:
            # sub-pixel stage on patches that touch a mask: one window common to both patches
            win, masked, w2 = self._common_windows(edge0, edge1, ys, xs, ym, xm, d)
            rw = _prep(self._cut(rep1, ys, xs), win)
            fr = _fft2(rw)
        delta = np.zeros((n, 2))
        if self.resample_iterations == 0:
            xw = _zero_nyquist(xw * sgn)
            d, peak, _ = _surface_newton(xw, np.rint(d))
            mw = _prep(self._recut(rep0, ym, xm, d), win) * sgn
            fm = _fft2(mw)
            x = fm * np.conj(fr)
        # re-cut at the sub-pixel position (Fourier shift), estimate the small residual, repeat
        for _ in range(self.resample_iterations):
            mw, fm, x, xw, delta, peak = self._refine(rep0, ym, xm, d, win, sgn, fr, weights)
            d = d + delta
        if masked.any() and self.resample_iterations > 0:
            # the common window pulls each residual towards the current estimate (by ~20 % of it on
            # masked real tiles), so the masked patches iterate further, until the residuals vanish
            idx = np.flatnonzero(masked)
            for _ in range(self.masked_iterations):
                if not len(idx):
                    break
                part = self._refine(rep0, ym[idx], xm[idx], d[idx], win[idx], sgn[idx], fr[idx], weights)
                for whole, p_ in zip((mw, fm, x, xw, delta, peak), part):
                    whole[idx] = p_
                d[idx] += part[4]
                idx = idx[np.abs(part[4]).max(axis=1) >= 1e-3]  # the converged ones stop
        # distinctiveness on the aligned surface (peak at zero) with the interpolated peak height, so
        # the confidence does not depend on the sub-pixel phase of the displacement
        if self.resample_iterations > 0:
            _, best, second, _ = _integer_peak(xw, self.search_radius)
        peak = np.maximum(peak, best)
        dist = np.where(peak > 0, 1.0 - second / np.where(peak > 0, peak, 1.0), 0.0)
        # NCC of the aligned windowed representations, at the final sub-pixel position (Parseval)
        hw = x.shape[-1] * x.shape[-2]
        num = (x * _ramp(delta, x.shape[-2:])).real.sum(axis=(1, 2), dtype=np.float64) / hw
        e_r = (np.abs(rw) ** 2).sum(axis=(1, 2), dtype=np.float64)
        e_m = (np.abs(mw) ** 2).sum(axis=(1, 2), dtype=np.float64)
        ncc = num / np.sqrt(np.maximum(e_r * e_m, 1e-30))
        sig2 = self._sigma2(fm, num, e_r, e_m, w2)
        disp = d + off[None, :].astype(np.float64)
        # a common window that keeps too little of the Hann window's energy measures too little content
        small = masked & (w2 < _MIN_WINDOW_ENERGY * self._w2)
        disp[small] = np.nan
        return disp, ncc, dist, sig2

    def _refine(self, rep0, ym, xm, d, win, sgn, fr, weights):
        """One Fourier re-cut round at displacement ``d``: ``(mw, fm, x, xw, delta, peak)``, the
        windowed moving patches, their spectra, the raw and weighted cross spectra, the residual
        displacement (N, 2) and the surface peak (N,)."""
        mw = _prep(self._recut(rep0, ym, xm, d), win) * sgn
        fm = _fft2(mw)
        x, xw = _cross_power(fm, fr, self.whiten, self.whiten_floor, weights)
        _zero_nyquist(xw)
        delta, peak, _ = _surface_newton(xw, np.zeros((len(d), 2)), iterations=3, max_dev=0.75)
        return mw, fm, x, xw, delta, peak

    def _common_windows(self, edge0, edge1, ys, xs, ym, xm, d):
        """Per-patch windows ``(N, P, P)`` for the sub-pixel stage, a bool (N,) of the patches that
        touch a mask, and the windows' energies ``Σ w²`` (N,).

        Masks sit on each image's own pixel grid: their edges move by whole pixels when the content
        moves by a fraction, so a patch whose support ends at a mask edge is pulled towards the
        integer displacement (0.2 px per patch on a sub-pixel shift with 10 % masked, before this).
        Here both patches get the *same* window, the Hann window times a raised-cosine ramp inside
        the intersection of the reference patch's full-weight pixels and the moving patch's (cut at
        the rounded current displacement, eroded by ``_COMMON_ERODE`` px for the rounding): the
        distance to the intersection's edge is the smaller of the two distances. Like the Hann
        window it then only pulls the residual towards the current estimate, so the Fourier re-cut
        iterations converge to the displacement of the content alone. ``edge0``/``edge1``: distance
        (px) of every padded-tile pixel to the nearest pixel that is not at full weight, or None;
        ``d`` (N, 2) is the current displacement relative to ``(xm, ym)``.
        """
        p, n = self.patch_size, len(ys)
        dmin = np.full((n, p, p), np.inf, np.float32)
        if edge1 is not None:
            dmin = np.minimum(dmin, self._cut(edge1, ys, xs))
        if edge0 is not None:
            di = np.rint(d).astype(int)
            dmin = np.minimum(dmin, self._cut(edge0, ym + di[:, 1], xm + di[:, 0]) - _COMMON_ERODE)
        masked = (dmin < _COMMON_TAPER_PX + 0.5).reshape(n, -1).any(axis=1)
        wins = np.broadcast_to(self._win.astype(np.float32), (n, p, p)).copy()
        wins[masked] *= _raised_cosine(dmin[masked], _COMMON_TAPER_PX)
        w2 = (wins.astype(np.float64) ** 2).sum(axis=(1, 2))
        return wins, masked, w2

    def _sigma2(self, fm, num, e_r, e_m, w2=None):
        """Translation variance (px², mean of both axes) of a least-squares fit ``r ≈ a·m(p + δ)``.

        ``Cov(δ) = s² (a² Σ ∇m ∇mᵀ)⁻¹ · c``: ``s²`` the residual variance after the best gain ``a``
        (per unit window energy), the gradient sums from the spectrum of the aligned moving patch
        (Parseval), ``c`` the correlation area of the smoothed representation (≈ 4πσ², ≥ 1), times the
        calibration ``sigma2_scale``.
        """
        p = self.patch_size
        f = 2 * np.pi * _freqs(p) / p
        pw = (np.abs(fm) ** 2).astype(np.float64) / (p * p)
        sxx = (pw * (f[None, None, :] ** 2)).sum(axis=(1, 2))
        syy = (pw * (f[None, :, None] ** 2)).sum(axis=(1, 2))
        sxy = (pw * (f[None, :, None] * f[None, None, :])).sum(axis=(1, 2))
        gain = num / np.maximum(e_m, 1e-30)
        s2 = np.maximum(e_r - gain * num, 0.0) / np.maximum(self._w2 if w2 is None else w2, 1e-30)
        det = sxx * syy - sxy * sxy
        tr_inv = (sxx + syy) / np.maximum(det, 1e-30)
        corr_area = max(1.0, 4 * np.pi * self.sigma**2)
        var = self.sigma2_scale * corr_area * s2 * tr_inv / (2.0 * np.maximum(gain**2, 1e-30))
        var = np.where((det > 0) & (gain > 0), var, 100.0)
        return np.clip(var, 1e-4, 100.0)
