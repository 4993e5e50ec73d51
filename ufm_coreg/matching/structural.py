"""The structural matcher: dense oriented-gradient channels (CFOG) and template NCC, for SAR ↔ optical.

Gradient phase correlation (:mod:`ufm_coreg.matching.classical`) assumes that the two images share
their edges up to sign and contrast. Between a SAR backscatter image and an optical band they do not:
speckle, layover and the different physics give each image edges the other lacks, and the shared
structure (field and parcel boundaries, roads, shores, built-up blocks) shows with unrelated
contrast. The structural matcher compares the *shape* of the local gradient distribution instead, as
CFOG does (Ye, Bruzzone, Shan, Bovolo & Zhu, "Fast and robust matching for multimodal remote sensing
image registration", IEEE TGRS 57(11), 2019):

1. **Normalise** each tile (:func:`ufm_coreg.modalities.normalize`; SAR is matched in dB, so a
   difference of neighbouring pixels is a log ratio, which is what speckle-robust SAR edge detectors
   use); invalid pixels are filled with the valid mean, and the features are zero within a margin of
   them.
2. **Channels of oriented gradients**: for ``orientations`` directions θ_k in [0°, 180°) the channel
   ``|cos θ_k·gx + sin θ_k·gy|`` (unsigned: a contrast inversion between the images changes nothing),
   each smoothed by a Gaussian of ``cell_sigma`` px, then by [1, 2, 1] across neighbouring
   orientations, then normalised to unit length per pixel (the absolute gradient strength, which the
   two sensors do not share, drops out).
3. **Global shift**: whole-tile correlation of the feature stacks (summed over channels, whitened),
   peak within ``max_shift``.
4. **Local templates** on a regular lattice of the reference tile (``template_size`` 96 px, ``step``
   32): the normalised cross-correlation of all channels at once over a search window of ±
   ``search_radius`` px around the global shift (FFT; the search window's local energy from box sums),
   integer peak and a parabolic vertex per axis for the sub-pixel part.
5. **Confidence** = NCC at the peak × distinctiveness (1 − best NCC outside ±3 px / peak), rescaled so
   that the engine's default threshold (0.2) separates the two populations measured on real
   Sentinel-1/Sentinel-2 tiles (see :data:`CONFIDENCE_SCALE`). **sigma2** from the peak's curvature
   and height (``(1 − ncc) / curvature`` × a factor calibrated on the same tiles).

Measured (``python benchmarks/bench_structural.py``: the S1 band shifted by (3.37, −2.61) px and
matched against the S2 band, one tile): on the Sen1Floods11 S1 VV ↔ S2 red chip the displacements
deviate from shift + the pair's own offset by 0.43 px (median) and 96 % of 169 templates lie within
1 px (classical matcher: 38 matches, 42 %); GeFolki S1/S2 0.54 px, 83 % of 121; the two SEN12MS-CR
samples (256²) 0.43 and 0.64 px, 100 % and 71 % of 23 and 21 (classical: 25 % and 0 % of 4 and 2).
The pair's own offset — Sen1Floods11 (−0.41, −0.73) px, measured on the unshifted pair — is the
same for every applied shift, so it belongs to the data (its provenance says ≤ 1 px), not to the
method. Sub-pixel locking, each template against itself unshifted over a sweep of fractional shifts:
≤ 0.026 px.

:func:`masked_shift` correlates two whole feature stacks over their overlap (masked NCC): the UFM
matcher's correlation hypothesis on small pairs, whose shift may be a quarter of the image.

Output: like the classical matcher, one match per retained template, ``keypoints1`` = template centre
in the reference tile, ``keypoints0`` = centre + displacement in the moving tile (x = column,
y = row, 0-based pixel centres). Deterministic. Tiles must have the same size (one work grid).
"""
from __future__ import annotations

import logging
import os
import time
from typing import Sequence

import numpy as np

from ..errors import ConfigError
from ..modalities import normalize
from .base import MatchResult, PerPairBatch, available_cores, drop_invalid, lattice_starts, same_grid_masks

log = logging.getLogger(__name__)

__all__ = ["StructuralMatcher", "cfog_features", "refine_correspondences", "masked_shift", "hide_masked",
           "screened_correlation"]

#: confidence = clip(ncc × distinctiveness × CONFIDENCE_SCALE, 0, 1); see the module doc
CONFIDENCE_SCALE = 5.0
#: sigma2 = SIGMA2_SCALE × (1 - ncc) / curvature, curvature = mean negative second difference of the
#: NCC surface at its peak (per px²)
SIGMA2_SCALE = 0.005
#: the second peak is searched outside ± this many px of the first
_EXCLUDE_PX = 3
#: most templates in the coarse vote of a tile
_MAX_VOTES = 36
#: templates processed per FFT batch (bounds the memory to ~30 MB per batch at the defaults)
_BATCH = 32
#: ... and fewer when their search windows are large: each batch's stack of windows (C × n × n
#: float32) stays within this many bytes (a vote searching ± 96 px holds 256² windows; the tiles' own
#: searches, ± 8 and ± 16 px around 96-px templates, keep the 32)
_BATCH_BYTES = 16 * 1024 * 1024
#: :func:`screened_correlation`: the tile's own displacement is searched within ± this (px, at most a
#: quarter of the tile's smaller side) ...
SCREENED_TILE_SHIFT = 24.0
#: ... then windows of this side (px, at most half the tile's smaller side), this far apart, are
#: searched ± SCREENED_RADIUS px around it. On the Landsat-8 B10 -> red scene of docs/trust.md
#: (its benchmark warps, an affine fitted to the windows on the screen's mask): 96-px windows every
#: 48 px 0.20-0.21 px (shift, affine) and 0.62 px (poly2); 128 every 64: 0.35 / 0.49 / 0.55 px;
#: 96 every 32: 0.25 / 0.25 / 0.55 px; 64 every 32: 0.31 / 0.18 / 0.78 px
SCREENED_WINDOW, SCREENED_STEP, SCREENED_RADIUS = 96, 48, 6
#: a window is searched when at least this share of it is clear (valid and unmasked) in the reference
SCREENED_MIN_CLEAR = 0.25
#: the masked areas grow by this many px before the features are zeroed: a coarser band blurs a
#: cloud's edge beyond the finer band's mask (on the Landsat-8 B10 -> red scene with the screen's
#: cloud rule: grown by 2-4 px the tile still correlates best at the clouds' displacement, 12 px off;
#: 6, 8 and 12 px find the ground, 0.22-0.33 px)
SCREENED_GROW_PX = 12


def cfog_features(
    img: np.ndarray, valid: np.ndarray | None = None, orientations: int = 9, sigma: float = 0.5,
    cell_sigma: float = 0.8,
) -> np.ndarray:
    """Channel features of oriented gradients, (orientations, H, W) float32, unit length per pixel.

    ``img``: a normalised 2-D image; ``valid``: True where usable (None = all). Invalid pixels are
    filled with the valid mean, and the features are zero within ``3 × (sigma + cell_sigma) + 2`` px
    of them (there they depend on the fill).
    """
    import cv2

    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"cfog_features needs a 2-D image, got shape {img.shape}")
    all_valid = valid is None or bool(np.all(valid))
    if not all_valid:
        img = img.copy()
        img[~valid] = float(img[valid].mean()) if valid.any() else 0.0
    sd = float(img.std())
    img = (img - float(img.mean())) / (sd if sd > 0 else 1.0)
    b = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img
    gx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    n = int(orientations)
    feats = np.empty((n,) + img.shape, np.float32)
    for k in range(n):
        t = np.pi * k / n
        ch = np.abs(np.float32(np.cos(t)) * gx + np.float32(np.sin(t)) * gy)
        feats[k] = cv2.GaussianBlur(ch, (0, 0), cell_sigma) if cell_sigma > 0 else ch
    feats = (np.roll(feats, 1, 0) + 2.0 * feats + np.roll(feats, -1, 0)) * np.float32(0.25)
    norm = np.sqrt((feats * feats).sum(0))
    floor = 0.01 * float(norm.mean()) + 1e-6  # flat areas stay near zero instead of amplified noise
    feats /= (norm + floor)[None]
    if not all_valid:
        margin = int(np.ceil(3.0 * (sigma + cell_sigma))) + 2
        bad = cv2.dilate((~valid).astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)) > 0
        feats[:, bad] = 0.0
    return feats


def template_side(h: int, w: int, template_size: int) -> int:
    """The template side used on an h×w tile: ``template_size``, but at most half the tile's smaller
    side (so that short strips get two rows of them), even, and at least 16."""
    return int(min(template_size, max(16, (min(h, w) // 2) // 2 * 2)))


def _confidence(ncc: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """CONFIDENCE_SCALE × NCC at the peak × distinctiveness, in [0, 1]."""
    return np.clip(CONFIDENCE_SCALE * np.clip(ncc, 0, 1) * np.clip(dist, 0, 1), 0.0, 1.0)


def _sigma2(ncc: np.ndarray, curv: np.ndarray) -> np.ndarray:
    """SIGMA2_SCALE × (1 - NCC) / peak curvature, in [1e-4, 100] px²."""
    return np.clip(SIGMA2_SCALE * (1.0 - np.clip(ncc, 0, 1)) / np.maximum(curv, 1e-6), 1e-4, 100.0)


def _fft_workers() -> int:
    """Threads for scipy.fft: ``OMP_NUM_THREADS`` when set (Dask workers set it to their thread
    count, so N worker processes on N cores do not each start N threads), else all cores."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        n = 0
    return n if n > 0 else -1


def _thread_count() -> int:
    """:func:`_fft_workers` as a number of threads: ``OMP_NUM_THREADS`` when set, else the cores
    this process may run on."""
    n = _fft_workers()
    return n if n > 0 else available_cores()


def _box_sums(x: np.ndarray, t: int) -> np.ndarray:
    """Sums over every t×t window of the last two axes (float64): shape (..., H - t + 1, W - t + 1)."""
    c = _cumsum2(x)
    return c[..., t:, t:] - c[..., :-t, t:] - c[..., t:, :-t] + c[..., :-t, :-t]


def _cumsum2(x: np.ndarray) -> np.ndarray:
    """Integral image of the last two axes of a 2-D or (C, H, W) array, float64, with a leading row
    and column of zeros (OpenCV's, several times faster than two numpy cumsums)."""
    import cv2

    if x.ndim == 2 or (x.ndim == 3 and x.shape[0] <= 512):
        src = x if x.ndim == 2 else np.moveaxis(x, 0, -1)
        if src.dtype not in (np.float32, np.float64):
            src = src.astype(np.float64)
        c = cv2.integral(np.ascontiguousarray(src), sdepth=cv2.CV_64F)
        return c if x.ndim == 2 else np.moveaxis(c, -1, 0)
    c = np.zeros(x.shape[:-2] + (x.shape[-2] + 1, x.shape[-1] + 1), np.float64)
    c[..., 1:, 1:] = np.cumsum(np.cumsum(x, -1, dtype=np.float64), -2)
    return c


class StructuralMatcher(PerPairBatch):
    """CFOG template matcher for cross-modal tiles on one work grid (see the module doc).

    Parameters
    ----------
    template_size: side of the reference templates (px, even ≥ 16); 96 default (64 measured less
        reliable on SAR: 73 % of the templates within 1 px on the Sen1Floods11 chip against 96 %,
        ``benchmarks/bench_structural.py --template-size 64``); tiles smaller than twice it use
        half the tile's smaller side.
    step: spacing of the template centres (px); default 32.
    max_shift: largest displacement searched by the global estimate (px, capped at half the tile);
        0: none, the local search is centred on zero displacement (tiles already aligned).
    search_radius: local search radius around the global shift (px); default 8.
    orientations: number of gradient orientations in [0°, 180°).
    sigma: Gaussian pre-smoothing before the gradients (px).
    cell_sigma: Gaussian smoothing of each orientation channel (px).
    min_confidence: matches below it are dropped (the engine's filter has its own threshold too).
    min_valid: smallest fraction of valid pixels in the template and in its search window.
    """

    name = "structural"

    def __init__(
        self,
        template_size: int = 96,
        step: int | None = 32,
        max_shift: float = 16.0,
        search_radius: int = 8,
        orientations: int = 9,
        sigma: float = 0.5,
        cell_sigma: float = 0.8,
        min_confidence: float = 0.05,
        min_valid: float = 0.9,
    ):
        template_size = int(template_size)
        if template_size < 16 or template_size % 2:
            raise ConfigError(f"template_size must be an even number ≥ 16, got {template_size}")
        if max_shift < 0:
            raise ConfigError(f"max_shift must be ≥ 0, got {max_shift}")
        if int(search_radius) < 2:
            raise ConfigError(f"search_radius must be ≥ 2, got {search_radius}")
        if int(orientations) < 3:
            raise ConfigError(f"orientations must be ≥ 3, got {orientations}")
        if sigma < 0 or cell_sigma < 0:
            raise ConfigError(f"sigma and cell_sigma must be ≥ 0, got {sigma} and {cell_sigma}")
        self.template_size = template_size
        self.step = int(step) if step else template_size // 3
        if self.step < 1:
            raise ConfigError(f"step must be ≥ 1, got {step}")
        self.max_shift = float(max_shift)
        self.search_radius = int(search_radius)
        self.orientations = int(orientations)
        self.sigma = float(sigma)
        self.cell_sigma = float(cell_sigma)
        self.min_confidence = float(min_confidence)
        self.min_valid = float(min_valid)

    def __repr__(self) -> str:
        return (
            f"StructuralMatcher(template_size={self.template_size}, step={self.step}, max_shift={self.max_shift}, "
            f"search_radius={self.search_radius})"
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
        v0, v1 = same_grid_masks("structural", image0, image1, mask0, mask1)
        if self._template_side(v0, v1) is None:
            return MatchResult.empty(reason="tile too small or mostly invalid", seconds=time.perf_counter() - t0)
        return self.match_features(self.features(image0, m0, v0), self.features(image1, m1, v1), v0, v1, t0)

    def _template_side(self, v0: np.ndarray, v1: np.ndarray) -> int | None:
        """:func:`template_side` for these tiles; None when they are too small or mostly invalid."""
        h, w = v1.shape
        t = template_side(h, w, self.template_size)
        if h < t or w < t or v0.mean() < self.min_valid * 0.25 or v1.mean() < self.min_valid * 0.25:
            return None
        return t

    def features(self, image: np.ndarray, modality: str, valid: np.ndarray) -> np.ndarray:
        """The CFOG features :meth:`match` computes for one image (normalised by ``modality``): for a
        caller that matches one reference against several moving images (guided re-matching) and
        passes them to :meth:`match_features`."""
        return cfog_features(normalize(image, modality, valid), valid, self.orientations, self.sigma,
                             self.cell_sigma)

    def match_features(self, f0: np.ndarray, f1: np.ndarray, v0: np.ndarray, v1: np.ndarray,
                       t0: float | None = None, box_search: bool = False) -> MatchResult:
        """:meth:`match` from the features of both tiles (:meth:`features`) and their validity
        (boolean, the tiles' size); ``t0``: the :func:`time.perf_counter` the reported time counts from.
        ``box_search``: with ``max_shift=0`` the local search computed one displacement at a time for
        all templates from integral images (:func:`_box_surfaces`) instead of one FFT per template:
        the same surfaces to float rounding, faster on a dense lattice searched over a small radius
        (the UFM matcher's guided and fine passes on pairs)."""
        t0 = time.perf_counter() if t0 is None else t0
        h, w = v1.shape
        t = self._template_side(v0, v1)
        if t is None:
            return MatchResult.empty(reason="tile too small or mostly invalid", seconds=time.perf_counter() - t0)
        # integral images of both validity masks, for the valid share of every template window
        c0, c1 = _cumsum2(v0.astype(np.float64)), _cumsum2(v1.astype(np.float64))
        max_shift = min(self.max_shift, min(h, w) / 2 - 2)
        # the moving features zero-padded once for both searches (the vote's and the local one)
        space = _SearchSpace(f0, max(self.search_radius, int(np.floor(max_shift))), t)
        d_glob, g_dist, g_how = self._coarse_shift(f0, f1, c0, c1, max_shift, t, space)
        off = np.rint(d_glob).astype(int)
        ys, xs = self._grid(off, c0, c1, t)
        if not len(ys):
            return MatchResult.empty(
                reason="no template with enough valid pixels", global_shift=d_glob.tolist(),
                seconds=time.perf_counter() - t0,
            )
        disp, ncc, dist, curv = self._local(f0, f1, ys, xs, off, t, space=space, box=box_search)
        conf = _confidence(ncc, dist)
        sig2 = _sigma2(ncc, curv)
        centres = np.stack([xs + (t - 1) / 2.0, ys + (t - 1) / 2.0], axis=1).astype(np.float64)
        kp0 = centres + disp
        ok = np.isfinite(kp0).all(1) & (conf >= self.min_confidence)
        res = MatchResult(
            kp0[ok], centres[ok], conf[ok], sig2[ok],
            {
                "matcher": "structural",
                "global_shift": [float(d_glob[0]), float(d_glob[1])],
                "global_distinctiveness": g_dist,
                "global_method": g_how,
                "n_patches": int(len(ys)),
                "support_px": t,
                "seconds": 0.0,
            },
        )
        res = drop_invalid(res, v0, v1)
        res.extras["seconds"] = time.perf_counter() - t0
        return res

    # ---------------------------------------------------------------------------------------------
    def _coarse_shift(self, f0, f1, c0, c1, max_shift, t, space=None):
        """The tile's displacement before the local search: ``(d, agreement, method)``.

        Templates on a coarser lattice (step = half the template size, at most ``_MAX_VOTES`` of
        them, evenly picked) search ± ``max_shift`` px; the median
        of the integer peaks of the confident ones (CONFIDENCE_SCALE × ncc × distinctiveness ≥ 0.2)
        is the estimate, ``agreement`` the share of them within 2 px of it. With fewer than three
        confident templates (or ``max_shift`` within the local search radius) the whole-tile
        correlation of the features decides (:func:`_global_shift`); ``max_shift`` 0: no shift (the
        local search alone, around zero)."""
        zero = np.zeros(2, int)
        if max_shift <= 0:  # the caller has aligned the tiles already (guided re-matching)
            return np.zeros(2), float("nan"), "none"
        R = int(np.floor(max_shift))
        if R > self.search_radius:
            ys, xs = self._grid(zero, c0, c1, t, step=max(self.step, t // 2))
            if len(ys) > _MAX_VOTES:  # evenly thinned: enough for a median, bounded cost per tile
                pick = np.unique(np.linspace(0, len(ys) - 1, _MAX_VOTES).round().astype(int))
                ys, xs = ys[pick], xs[pick]
            if len(ys) >= 3:
                disp, ncc, dist, _ = self._local(f0, f1, ys, xs, zero, t, r=R, space=space)
                ok = np.isfinite(disp).all(1) & (_confidence(ncc, dist) >= 0.2)
                if ok.sum() >= 3:
                    d = np.median(np.rint(disp[ok]), axis=0)
                    agree = float((np.abs(disp[ok] - d).max(1) <= 2.0).mean())
                    return d, agree, "template vote"
        d, distinct = _global_shift(f0, f1, max_shift)
        return d, distinct, "tile correlation"

    def _grid(self, off, c0, c1, t, step=None):
        """Template top-left corners (ys, xs) in the reference tile: the template valid enough, and the
        moving window it should match (the template moved by ``off``) inside the moving tile and valid
        enough too (``c0``/``c1``: :func:`_cumsum2` of the moving/reference validity). The search
        window (± ``r`` px around that window) may leave the tile: it is cut from zero-padded
        features (:meth:`_local`), which match nothing."""
        s = self.step if step is None else int(step)
        h, w = c1.shape[0] - 1, c1.shape[1] - 1

        ys, xs = np.meshgrid(lattice_starts(h, t, s), lattice_starts(w, t, s), indexing="ij")
        ys, xs = ys.ravel(), xs.ravel()
        my, mx = ys + int(off[1]), xs + int(off[0])
        inside = (my >= 0) & (my + t <= h) & (mx >= 0) & (mx + t <= w)
        ys, xs = ys[inside], xs[inside]
        keep = np.ones(len(ys), bool)
        for c, oy, ox in ((c1, 0, 0), (c0, int(off[1]), int(off[0]))):
            y0, x0 = ys + oy, xs + ox
            tot = c[y0 + t, x0 + t] - c[y0, x0 + t] - c[y0 + t, x0] + c[y0, x0]
            keep &= tot / (t * t) >= self.min_valid
        return ys[keep], xs[keep]

    def _local(self, f0, f1, ys, xs, off, t, r=None, space=None, box=False):
        """Per template: displacement (x, y), NCC at the peak, distinctiveness, peak curvature;
        the search window is ± ``r`` (default ``search_radius``) px around ``off``: one (x, y) offset
        for all templates or one per template ((N, 2) integers). ``space``: the :class:`_SearchSpace`
        of ``f0`` for templates of side ``t``, padded by at least ``r`` (built here when None).
        ``box``: when every offset is zero, the surfaces from :func:`_box_surfaces`."""
        from scipy import fft as sfft

        r = self.search_radius if r is None else int(r)
        if space is None or space.pad < r or space.t != t:
            space = _SearchSpace(f0, r, t)
        off = np.broadcast_to(np.asarray(off, dtype=int).reshape(-1, 2), (len(ys), 2))
        n, k = t + 2 * r, 2 * r + 1
        view1 = np.lib.stride_tricks.sliding_window_view(f1, (t, t), axis=(1, 2))
        # the moving window at ``off`` lies inside the tile (_grid), so a search window leaves it by at
        # most r px: zero features there (the padding), which match nothing
        view0 = np.lib.stride_tricks.sliding_window_view(space.f0p, (n, n), axis=(1, 2))
        win_c = np.lib.stride_tricks.sliding_window_view(space.box_c, (k, k), axis=(1, 2))
        win_q = np.lib.stride_tricks.sliding_window_view(space.box_q, (k, k))
        lead = space.pad - r  # search-window corners in the padded features are shifted by this
        disp = np.full((len(ys), 2), np.nan)
        ncc = np.zeros(len(ys))
        dist = np.zeros(len(ys))
        curv = np.zeros(len(ys))
        if box and len(ys) and not off.any():
            surf = _box_surfaces(space.f0p, space.pad, space.box_c, space.box_q, f1, ys, xs, t, r)
            _peaks(surf, r, off, (disp, ncc, dist, curv))
            return disp, ncc, dist, curv
        workers = _fft_workers()
        batch = max(1, min(_BATCH, _BATCH_BYTES // (f0.shape[0] * n * n * 4)))
        for a in range(0, len(ys), batch):
            sl = slice(a, a + batch)
            sy, sx = ys[sl] + off[sl, 1] + lead, xs[sl] + off[sl, 0] + lead
            T = np.ascontiguousarray(view1[:, ys[sl], xs[sl]].transpose(1, 0, 2, 3))  # (B, C, t, t)
            S = np.ascontiguousarray(view0[:, sy, sx].transpose(1, 0, 2, 3))  # (B, C, n, n)
            T = T - T.mean(axis=(2, 3), keepdims=True)
            e_t = (T.astype(np.float64) ** 2).sum(axis=(1, 2, 3))
            FT = sfft.rfft2(T, s=(n, n), workers=workers)
            FS = sfft.rfft2(S, workers=workers)
            cov = sfft.irfft2((FS * np.conj(FT)).sum(1), s=(n, n), workers=workers)[:, :k, :k].astype(np.float64)
            e_s = win_q[sy, sx] - (win_c[:, sy, sx] ** 2).sum(0) / (t * t)
            surf = cov / np.sqrt(np.maximum(e_s, 1e-12) * np.maximum(e_t, 1e-12)[:, None, None])
            _peaks(surf, r, off[sl], (disp[sl], ncc[sl], dist[sl], curv[sl]))
        return disp, ncc, dist, curv


class _SearchSpace:
    """The moving features zero-padded by ``pad`` px and their ``t``×``t`` box sums (every channel,
    and the summed squares), once per tile: the search windows' energies about their per-channel
    means, for every search of that tile with a radius up to ``pad``."""

    def __init__(self, f0: np.ndarray, pad: int, t: int):
        self.pad, self.t = int(pad), int(t)
        self.f0p = np.pad(f0, ((0, 0), (self.pad, self.pad), (self.pad, self.pad)))
        self.box_c = _box_sums(self.f0p, self.t)  # (C, H', W')
        self.box_q = _box_sums((self.f0p * self.f0p).sum(0), self.t)  # (H', W')


def _peaks(surf: np.ndarray, r: int, off: np.ndarray, out) -> None:
    """The peak of each NCC surface (``surf``: (B, k, k), displacements -``r`` … ``r`` around
    ``off`` (B, 2)) written into ``out`` = (disp, ncc, dist, curv) views of length B: integer peak
    and a parabolic vertex per axis (none on the window's border: no match), the NCC there,
    distinctiveness (1 − best NCC outside ± :data:`_EXCLUDE_PX` / peak) and curvature."""
    disp, ncc, dist, curv = out
    b, k = surf.shape[0], surf.shape[1]
    yy, xx = np.mgrid[0:k, 0:k]
    flat = surf.reshape(b, -1)
    idx = flat.argmax(1)
    iy, ix = np.unravel_index(idx, (k, k))
    j = np.arange(b)
    pk = flat[j, idx]
    far = (np.abs(yy[None] - iy[:, None, None]) > _EXCLUDE_PX) | (np.abs(xx[None] - ix[:, None, None]) > _EXCLUDE_PX)
    sec = np.where(far, surf, -np.inf).reshape(b, -1).max(1)
    # parabolic vertex per axis; a peak on the border of the search window has none (no match)
    inner = (iy > 0) & (iy < k - 1) & (ix > 0) & (ix < k - 1)
    y, x = np.clip(iy, 1, k - 2), np.clip(ix, 1, k - 2)
    pl, pr, pu, pd = surf[j, y, x - 1], surf[j, y, x + 1], surf[j, y - 1, x], surf[j, y + 1, x]
    cx, cy = pl - 2 * pk + pr, pu - 2 * pk + pd
    ok = inner & (cx < 0) & (cy < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = 0.5 * (pl - pr) / cx
        dy = 0.5 * (pu - pd) / cy
    g = j[ok]
    disp[g, 0] = ix[ok] - r + off[g, 0] + dx[ok]
    disp[g, 1] = iy[ok] - r + off[g, 1] + dy[ok]
    ncc[g] = pk[ok]
    with np.errstate(divide="ignore", invalid="ignore"):
        dist[g] = np.where(pk[ok] > 0, 1.0 - np.maximum(sec[ok], 0.0) / pk[ok], 0.0)
    curv[g] = -0.5 * (cx[ok] + cy[ok])


def _box_surfaces(f0p: np.ndarray, pad: int, box_c: np.ndarray, box_q: np.ndarray, f1: np.ndarray,
                  ys: np.ndarray, xs: np.ndarray, t: int, r: int) -> np.ndarray:
    """The NCC surfaces (N, k, k) of the templates of side ``t`` at (``ys``, ``xs``) of ``f1``
    searched ± ``r`` px around zero displacement in the moving features (``f0p``: zero-padded by
    ``pad`` >= ``r``, ``box_c``/``box_q`` its box sums, :class:`_SearchSpace`), one displacement at
    a time for all templates: the channel products of the two feature stacks at that displacement,
    summed over the channels, and their integral image sampled at each template. The same surfaces
    as the per-template FFT of :meth:`StructuralMatcher._local` (to float rounding); cheaper when the
    templates overlap densely and the radius is small (the fine pass: 32-px templates every 8 px,
    ± 4 px: 81 displacements against 3,721 templates on a 512-px image)."""
    import cv2

    k = 2 * r + 1
    y0, x0 = int(ys.min()), int(xs.min())
    y1, x1 = int(ys.max()) + t, int(xs.max()) + t
    ref = np.ascontiguousarray(f1[:, y0:y1, x0:x1], dtype=np.float32)
    ty, tx = ys - y0, xs - x0

    def box(c):  # t×t sums at the templates from an integral image (..., h + 1, w + 1)
        return c[..., ty + t, tx + t] - c[..., ty, tx + t] - c[..., ty + t, tx] + c[..., ty, tx]

    b1 = box(_cumsum2(ref))  # (C, N): the templates' channel sums
    e_t = box(_cumsum2((ref.astype(np.float64) ** 2).sum(0))) - (b1 ** 2).sum(0) / (t * t)
    mean_t = b1 / (t * t)
    cov = np.empty((len(ys), k, k))
    e_s = np.empty((len(ys), k, k))

    def rows(dys):  # the displacements of some rows of the search window, into cov / e_s
        prod = np.empty(ref.shape[1:], np.float32)
        for dy in dys:
            for dx in range(-r, r + 1):
                prod[:] = 0.0
                moved = f0p[:, pad + y0 + dy : pad + y1 + dy, pad + x0 + dx : pad + x1 + dx]
                for c in range(ref.shape[0]):
                    cv2.accumulateProduct(ref[c], moved[c], prod)
                b0 = box_c[:, ys + pad + dy, xs + pad + dx]  # (C, N): the search windows' channel sums
                # sum over the window of (template - its channel means) x moving features
                cov[:, dy + r, dx + r] = box(cv2.integral(prod, sdepth=cv2.CV_64F)) - (mean_t * b0).sum(0)
                e_s[:, dy + r, dx + r] = box_q[ys + pad + dy, xs + pad + dx] - (b0 ** 2).sum(0) / (t * t)

    # the rows on the available cores (OpenCV's products and integral images release the GIL; each
    # displacement is computed alone, so the surfaces do not depend on the thread count)
    n = min(_thread_count(), k)
    if n <= 1:
        rows(range(-r, r + 1))
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=n) as pool:
            list(pool.map(rows, [range(-r + i, r + 1, n) for i in range(n)]))
    return cov / np.sqrt(np.maximum(e_s, 1e-12) * np.maximum(e_t, 1e-12)[:, None, None])


def refine_correspondences(
    f0: np.ndarray, f1: np.ndarray, kp0: np.ndarray, kp1: np.ndarray, template_size: int = 48,
    radius: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel re-localisation of given correspondences by CFOG template NCC.

    ``f0``/``f1``: :func:`cfog_features` of the moving and the reference image (their own sizes);
    ``kp0``/``kp1``: (N, 2) matching points (x, y), pixel centres. A ``template_size`` template of
    ``f1`` centred at the rounded ``kp1`` is searched in ``f0`` within ± ``radius`` px of the rounded
    ``kp0`` (the same NCC, vertex and distinctiveness as the structural matcher). Returns
    ``(index, kp0_refined, kp1_template_centre, ncc, sigma2)`` for the correspondences that could be
    refined: template and search window inside the images, the peak inside the search window with a
    vertex (``index`` says which of the inputs they are)."""
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    t = int(template_size)
    z = np.zeros(0)
    if not len(kp0):
        return z.astype(int), z.reshape(0, 2), z.reshape(0, 2), z, z
    (h0, w0), (h1, w1) = f0.shape[1:], f1.shape[1:]
    half = (t - 1) / 2.0
    ys = np.rint(kp1[:, 1] - half).astype(int)
    xs = np.rint(kp1[:, 0] - half).astype(int)
    off = np.rint(kp0 - kp1).astype(int)
    my, mx = ys + off[:, 1], xs + off[:, 0]
    inside = (ys >= 0) & (xs >= 0) & (ys + t <= h1) & (xs + t <= w1)
    inside &= (my >= 0) & (mx >= 0) & (my + t <= h0) & (mx + t <= w0)
    idx = np.flatnonzero(inside)
    if not len(idx):
        return z.astype(int), z.reshape(0, 2), z.reshape(0, 2), z, z
    disp, ncc, _, curv = StructuralMatcher(search_radius=int(radius))._local(
        f0, f1, ys[idx], xs[idx], off[idx], t
    )
    centres = np.stack([xs[idx] + half, ys[idx] + half], axis=1)
    ok = np.isfinite(disp).all(1)
    sig2 = _sigma2(ncc, curv)
    return idx[ok], (centres + disp)[ok], centres[ok], ncc[ok], sig2[ok]


def _global_shift(f0: np.ndarray, f1: np.ndarray, max_shift: float) -> tuple[np.ndarray, float]:
    """Displacement (x, y) of the moving features ``f0`` relative to ``f1`` by whitened whole-tile
    correlation summed over channels (integer peak + parabolic vertex), and its distinctiveness."""
    from scipy import fft as sfft

    c, h, w = f1.shape
    wy = np.hanning(h).astype(np.float32)
    wx = np.hanning(w).astype(np.float32)
    win = np.outer(wy, wx)
    a = (f0 - f0.mean(axis=(1, 2), keepdims=True)) * win
    b = (f1 - f1.mean(axis=(1, 2), keepdims=True)) * win
    workers = _fft_workers()
    cross = (sfft.rfft2(a, workers=workers) * np.conj(sfft.rfft2(b, workers=workers))).sum(0)
    mag = np.abs(cross)
    cross /= mag + 0.1 * float(mag.mean()) + 1e-12
    surf = np.fft.fftshift(sfft.irfft2(cross, s=(h, w), workers=workers))
    cy, cx = h // 2, w // 2
    m = int(np.floor(max_shift))
    region = surf[cy - m: cy + m + 1, cx - m: cx + m + 1]
    iy, ix = np.unravel_index(int(region.argmax()), region.shape)
    pk = float(region[iy, ix])
    d = np.array([ix - m, iy - m], np.float64)
    if 0 < ix < region.shape[1] - 1 and 0 < iy < region.shape[0] - 1:
        l, rr = region[iy, ix - 1], region[iy, ix + 1]
        u, dd = region[iy - 1, ix], region[iy + 1, ix]
        den_x, den_y = l - 2 * pk + rr, u - 2 * pk + dd
        if den_x < 0:
            d[0] += 0.5 * (l - rr) / den_x
        if den_y < 0:
            d[1] += 0.5 * (u - dd) / den_y
    far = region.copy()
    far[max(0, iy - _EXCLUDE_PX): iy + _EXCLUDE_PX + 1, max(0, ix - _EXCLUDE_PX): ix + _EXCLUDE_PX + 1] = -np.inf
    sec = float(far.max()) if np.isfinite(far).any() else 0.0
    distinct = 1.0 - max(sec, 0.0) / pk if pk > 0 else 0.0
    return d, float(distinct)


def _masked_surface(f0: np.ndarray, f1: np.ndarray, R: int, min_overlap: float, centre=(0, 0)) -> np.ndarray | None:
    """The masked NCC surface of :func:`masked_shift`, ``(2R + 1, 2R + 1)`` displacements around the
    integer ``centre`` (x, y), ``-inf`` where the overlap is below ``min_overlap``; None when no
    displacement overlaps enough."""
    from scipy import fft as sfft

    f0 = np.asarray(f0, np.float32)
    f1 = np.asarray(f1, np.float32)
    m0 = (f0 != 0).any(0).astype(np.float32)
    m1 = (f1 != 0).any(0).astype(np.float32)
    cx, cy = (int(c) for c in centre)
    # padded so that no displacement within reach wraps onto another one
    H = sfft.next_fast_len(max(f0.shape[1], f1.shape[1]) + R + abs(cy) + 1, real=True)
    W = sfft.next_fast_len(max(f0.shape[2], f1.shape[2]) + R + abs(cx) + 1, real=True)
    workers = _fft_workers()

    def fwd(x):
        return sfft.rfft2(x, s=(H, W), workers=workers)

    def corr(A, B):  # c[d] = sum_p a(p + d) b(p), every d modulo (H, W)
        return sfft.irfft2(A * np.conj(B), s=(H, W), workers=workers)

    F0, F1 = fwd(f0), fwd(f1)  # the masks are where the features are non-zero: f * m = f
    M0, M1 = fwd(m0), fwd(m1)
    n = corr(M0, M1)
    s0 = corr(F0, M1[None])  # per channel: the moving features summed over the overlap
    s1 = corr(M0[None], F1)
    cov = corr(F0, F1).sum(0)
    q0 = corr(fwd((f0 * f0).sum(0)), M1)
    q1 = corr(M0, fwd((f1 * f1).sum(0)))
    ys = (np.arange(-R, R + 1) + cy) % H
    xs = (np.arange(-R, R + 1) + cx) % W
    pick = np.ix_(ys, xs)
    n, cov, q0, q1 = n[pick], cov[pick], q0[pick], q1[pick]
    s0, s1 = s0[(slice(None),) + pick], s1[(slice(None),) + pick]
    nn = np.maximum(n, 1e-9)
    e0 = q0 - (s0 * s0).sum(0) / nn
    e1 = q1 - (s1 * s1).sum(0) / nn
    surf = (cov - (s0 * s1).sum(0) / nn) / np.sqrt(np.maximum(e0, 1e-12) * np.maximum(e1, 1e-12))
    enough = n >= float(min_overlap) * min(float(m0.sum()), float(m1.sum())) - 0.5
    if not enough.any():
        return None
    return np.where(enough, surf, -np.inf)


def masked_shift(f0: np.ndarray, f1: np.ndarray, max_shift: float, min_overlap: float = 0.4,
                 centre=(0.0, 0.0)) -> tuple[np.ndarray, float, float]:
    """The displacement (x, y) that best aligns two whole feature stacks: the moving features ``f0``
    (C, H0, W0) at ``p + d`` against the reference's ``f1`` (C, H1, W1) at ``p``, by masked
    normalised cross-correlation (Padfield, "Masked object registration in the Fourier domain",
    IEEE TIP 21(5), 2012): at every displacement within ± ``max_shift`` px of ``centre`` the NCC of
    all channels at once over the pixels where both stacks are non-zero (:func:`cfog_features`
    zeroes invalid pixels and their margins), from FFTs of the features, their squares and the masks.
    Unlike the whitened, windowed whole-tile correlation of :func:`_global_shift` the overlap is
    measured as it is, so a shift of a quarter of the image is found as well as a small one.
    Displacements whose overlap is less than ``min_overlap`` of the smaller stack's non-zero pixels
    are not considered. Returns ``(d, ncc, distinctiveness)``: integer peak plus a parabolic vertex
    per axis, the NCC there, and 1 − the best NCC outside ± 3 px / the peak; ``d`` is NaN when no
    displacement overlaps enough."""
    R = int(np.floor(max_shift))
    cx, cy = (int(round(float(c))) for c in centre)
    surf = _masked_surface(f0, f1, R, min_overlap, (cx, cy))
    if surf is None:
        return np.full(2, np.nan), 0.0, 0.0
    iy, ix = np.unravel_index(int(surf.argmax()), surf.shape)
    pk = float(surf[iy, ix])
    d = np.array([ix - R + cx, iy - R + cy], np.float64)
    for axis, (a, b) in enumerate(((surf[iy, ix - 1] if ix > 0 else -np.inf, surf[iy, ix + 1] if ix < 2 * R else -np.inf),
                                   (surf[iy - 1, ix] if iy > 0 else -np.inf, surf[iy + 1, ix] if iy < 2 * R else -np.inf))):
        den = a - 2.0 * pk + b
        if np.isfinite(den) and den < 0:
            d[axis] += 0.5 * (a - b) / den
    far = surf.copy()
    far[max(0, iy - _EXCLUDE_PX): iy + _EXCLUDE_PX + 1, max(0, ix - _EXCLUDE_PX): ix + _EXCLUDE_PX + 1] = -np.inf
    sec = float(far.max()) if np.isfinite(far).any() else 0.0
    distinct = 1.0 - max(sec, 0.0) / pk if pk > 0 else 0.0
    return d, pk, float(distinct)


def hide_masked(features: np.ndarray, clear: np.ndarray | None, grow_px: int = SCREENED_GROW_PX) -> np.ndarray:
    """``features`` (C, H, W) zeroed, in place, where ``clear`` (H, W; True = unmasked, None =
    nothing masked) is False, the masked areas grown by ``grow_px``; :func:`masked_shift` then leaves
    those pixels out of both sides' statistics. Returns ``features``."""
    if clear is not None and not np.all(clear):
        import cv2

        k = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
        features[:, cv2.dilate((~np.asarray(clear, bool)).astype(np.uint8), k) > 0] = 0.0
    return features


def screened_correlation(image0: np.ndarray, image1: np.ndarray, modalities: Sequence[str], valid0: np.ndarray,
                         valid1: np.ndarray, clear0: np.ndarray | None, clear1: np.ndarray | None,
                         tile_shift: float = SCREENED_TILE_SHIFT) -> MatchResult:
    """Match moving ``image0`` to reference ``image1`` (one work grid) where masks hide moving content
    (clouds): CFOG features computed over each image's valid data (``valid0``/``valid1``), then zeroed
    where its mask hides it, grown by :data:`SCREENED_GROW_PX` (``clear0``/``clear1``: True = unmasked,
    None = nothing masked), and
    masked NCC (:func:`masked_shift`) over the pixels clear in both, first for the whole tile
    (± ``tile_shift`` px; 0: none, the tiles are aligned already), then for a lattice of windows (:data:`SCREENED_WINDOW` px every
    :data:`SCREENED_STEP`, ± :data:`SCREENED_RADIUS` px around the tile's displacement). A mask's
    outline is then no structure of either image: features computed after masking have edges
    along it, which the template matchers find in both images (and which move with the clouds).
    Output as :meth:`StructuralMatcher.match`: one match per window, ``keypoints1`` the centroid of
    its clear pixels (where it measures, so that the engine's GCPs fall mostly outside the masks), with
    the confidence and sigma2 of the structural matcher, none on an invalid or masked pixel;
    ``extras["global_shift"]`` the tile's."""
    t0 = time.perf_counter()
    m0, m1 = (tuple(modalities) + ("optical", "optical"))[:2]
    v0, v1 = same_grid_masks("screened correlation", image0, image1, valid0, valid1)
    f0 = hide_masked(cfog_features(normalize(image0, m0, v0), v0), clear0)
    f1 = hide_masked(cfog_features(normalize(image1, m1, v1), v1), clear1)
    h, w = v1.shape
    d0, ncc0, dist0 = masked_shift(f0, f1, min(tile_shift, min(h, w) / 4.0)) if tile_shift > 0 else (np.zeros(2), 0.0, 0.0)
    info = {"matcher": "screened correlation", "global_shift": [float(v) for v in d0],
            "global_distinctiveness": float(dist0)}
    if not np.isfinite(d0).all():
        return MatchResult.empty(reason="too little of the tile clear in both images",
                                 seconds=time.perf_counter() - t0, **info)
    t = template_side(h, w, SCREENED_WINDOW)
    r, c = SCREENED_RADIUS, np.rint(d0).astype(int)
    pad = r + int(np.abs(c).max())
    f0p = np.pad(f0, ((0, 0), (pad, pad), (pad, pad)))  # zero features: outside, they match nothing
    starts = [(y, x) for y in lattice_starts(h, t, SCREENED_STEP) for x in lattice_starts(w, t, SCREENED_STEP)]
    surfaces, centres = [], []
    for y, x in starts:
        b = f1[:, y:y + t, x:x + t]
        if (b != 0).any(0).mean() < SCREENED_MIN_CLEAR:
            continue
        y0, x0 = y + c[1] - r + pad, x + c[0] - r + pad
        surf = _masked_surface(f0p[:, y0:y0 + t + 2 * r, x0:x0 + t + 2 * r], b, r, 0.5, (r, r))
        if surf is not None:
            surfaces.append(np.where(np.isfinite(surf), surf, -1.0))
            yy, xx = np.nonzero((b != 0).any(0))  # the window's clear part: where it measures
            centres.append((x + float(xx.mean()), y + float(yy.mean())))
    n = len(surfaces)
    disp, ncc, dist, curv = np.full((n, 2), np.nan), np.zeros(n), np.zeros(n), np.zeros(n)
    if n:
        _peaks(np.stack(surfaces), r, np.broadcast_to(c, (n, 2)), (disp, ncc, dist, curv))
    centres = np.asarray(centres, np.float64).reshape(-1, 2)
    conf = _confidence(ncc, dist)
    kp0 = centres + disp
    ok = np.isfinite(kp0).all(1) & (conf > 0)
    res = MatchResult(kp0[ok], centres[ok], conf[ok], _sigma2(ncc, curv)[ok],
                      {**info, "n_patches": n, "support_px": t, "seconds": 0.0})
    # a match on a masked pixel is dropped, as the engine drops any matcher's
    res = drop_invalid(res, v0 if clear0 is None else v0 & clear0, v1 if clear1 is None else v1 & clear1)
    res.extras["seconds"] = time.perf_counter() - t0
    return res
