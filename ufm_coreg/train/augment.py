"""The paper's data augmentation (§3.2) with exact geometry, the GT matrix and fine targets.

For a :class:`~ufm_coreg.train.sources.PairView` (images A, B and ``H_ab``: A px -> B px) one training
pair (I_a, I_b) of ``crop`` = (h, w) pixels is made from sampling maps (out px -> src px, see
:mod:`geometry`):

- ``T_a = Trans(c_a) · Scale(s) · Rot(k·90°) · Mirror/Flip · Trans(-crop centre)``: a random crop of A
  around ``c_a`` with a random zoom ``s``, a random quarter turn, mirror (left-right) and flip
  (up-down) — shared by both images, so they change the look of the pair but not its relative geometry;
- ``R`` (I_a px -> I_b px): the *relative* transform the network must recover — a random similarity
  (rotation, scale, shift) about the crop centre plus a small perspective jitter of the corners;
- ``T_b = H_ab · T_a · R⁻¹``, so that the exact ground truth of the pair is ``H_{I_a -> I_b} = R``
  whatever ``H_ab`` was (an SRIF 60° rotation, a 2× pan band, the identity of a single image).

Then, per image: per-modality normalisation to [0, 1] (``modalities.normalize`` on the valid pixels),
optional SAR simulation (:func:`simulate_sar`), intensity jitter (gamma, contrast, brightness),
Gaussian noise, and random masking of a fraction ``mask_fraction`` (paper: 20-40 %) of the coarse
8×8 patches (pixels set to ``mask_fill``). The GT matrix follows :mod:`gt`: masked or invalid cells
have empty rows and columns, cells whose centre leaves I_b have empty rows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
import numpy as np

from ..errors import ConfigError
from ..modalities import normalize
from . import geometry as G
from .gt import PATCH, cell_fraction, coarse_gt_indices

__all__ = ["AugmentConfig", "TrainPair", "Augmenter", "simulate_sar", "VAL_AUGMENT"]


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation settings (all ranges are closed intervals; probabilities in [0, 1])."""

    mirror_prob: float = 0.5  #: left-right mirror of the pair (shared)
    flip_prob: float = 0.5  #: up-down flip of the pair (shared)
    rot90: bool = True  #: random quarter turns of the pair (shared)
    zoom: tuple = (0.8, 1.25)  #: source pixels per crop pixel (log-uniform, shared)
    rel_rotation_deg: float = 5.0  #: relative rotation, uniform in ±this ...
    rel_rotation_wide_deg: float = 20.0  #: ... or, with rel_rotation_wide_prob, in ±this
    rel_rotation_wide_prob: float = 0.25
    rel_scale: float = 0.1  #: relative scale in [1/(1+x), 1+x] (log-uniform)
    rel_shift_px: float = 32.0  #: relative shift, uniform in a disc of this radius
    corner_jitter_px: float = 2.0  #: perspective: each corner of I_b moved by up to this
    gamma: tuple = (0.7, 1.4)  #: intensity gamma (log-uniform), per image
    contrast: float = 0.15  #: contrast factor in 1 ± x, per image
    brightness: float = 0.08  #: additive brightness in ± x, per image
    noise_std: tuple = (0.0, 0.03)  #: Gaussian noise standard deviation, per image
    mask_prob: float = 1.0  #: probability that an image gets random patch masking
    mask_fraction: tuple = (0.2, 0.4)  #: fraction of coarse patches masked (paper: 20-40 %)
    mask_fill: float = 0.0  #: pixel value of masked patches
    min_cell_valid: float = 0.5  #: a coarse cell is valid when this fraction of its pixels is
    min_matches: int = 16  #: resample the crop (up to ``retries`` times) below this many GT matches
    retries: int = 8
    antialias: bool = True
    normalize: bool = True  #: per-modality [0, 1] stretch (off only in tests by construction)
    sar_looks: tuple = (1.0, 4.0)  #: speckle looks for simulated SAR (gamma shape)

    def __post_init__(self):
        for name in ("zoom", "gamma", "noise_std", "mask_fraction", "sar_looks"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or v[0] > v[1]:
                raise ConfigError(f"augment.{name} must be a range [low, high], got {getattr(self, name)}")
            object.__setattr__(self, name, v)
        for name in ("mirror_prob", "flip_prob", "rel_rotation_wide_prob", "mask_prob"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ConfigError(f"augment.{name} must be a probability in [0, 1]")
        if not 0.0 <= self.mask_fraction[0] <= self.mask_fraction[1] < 1.0:
            raise ConfigError("augment.mask_fraction must lie in [0, 1)")

    @classmethod
    def from_dict(cls, d: dict | None) -> "AugmentConfig":
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown augment key(s) {sorted(unknown)}; known: {sorted(names)}")
        return cls(**d)


#: deterministic, label-preserving settings used to build validation pairs
VAL_AUGMENT = AugmentConfig(mirror_prob=0.0, flip_prob=0.0, rot90=False, zoom=(1.0, 1.0), rel_rotation_deg=5.0,
                            rel_rotation_wide_prob=0.0, rel_scale=0.05, rel_shift_px=30.0, corner_jitter_px=0.0,
                            gamma=(1.0, 1.0), contrast=0.0, brightness=0.0, noise_std=(0.0, 0.0), mask_prob=0.0)


@dataclass
class TrainPair:
    """One augmented pair. Images are float32 (h, w); cells are token-indexed (r * w/8 + c)."""

    image0: np.ndarray
    image1: np.ndarray
    valid0: np.ndarray  #: bool (h, w) pixels with data
    valid1: np.ndarray
    cells_valid0: np.ndarray  #: bool (N0,) cells with data (the model's mask0)
    cells_valid1: np.ndarray
    masked0: np.ndarray  #: bool (N0,) randomly masked cells
    masked1: np.ndarray
    gt_j: np.ndarray  #: int64 (N0,) matching cell of image1 or -1 (the GT matrix, one 1 per row at most)
    pts1: np.ndarray  #: float64 (N0, 2) true position in image1 of every cell centre of image0
    H_01: np.ndarray  #: 3×3 exact map image0 px -> image1 px (= R)
    modalities: tuple[str, str]
    source: str = ""
    F_01: np.ndarray | None = None  #: fundamental matrix when only relative geometry is known
    meta: dict = field(default_factory=dict)

    @property
    def n_matches(self) -> int:
        return int((self.gt_j >= 0).sum())


def simulate_sar(x: np.ndarray, valid: np.ndarray, rng: np.random.Generator,
                 looks: tuple[float, float] = (1.0, 4.0)) -> np.ndarray:
    """SAR-like image from a [0, 1] optical image (switchable; off by default, see configs).

    A random non-monotonic radiometric transfer (a mix of x, 1 - x and |x - t|, as backscatter is not
    a monotonic function of reflectance), multiplicative gamma speckle with L looks
    (``Gamma(L, 1/L)``, L log-uniform in ``looks``), conversion to dB (log radiometry) and a robust
    stretch back to [0, 1]."""
    w = rng.dirichlet([1.0, 0.6, 0.6])
    t = rng.uniform(0.2, 0.8)
    base = w[0] * x + w[1] * (1.0 - x) + w[2] * np.abs(x - t) * 2.0
    base = np.clip(base, 0.0, None) ** rng.uniform(1.0, 2.5) + 0.02
    L = math.exp(rng.uniform(math.log(looks[0]), math.log(looks[1])))
    speckle = rng.gamma(L, 1.0 / L, size=x.shape)
    db = 10.0 * np.log10(base * speckle + 1e-4)
    return normalize(db.astype(np.float32), "sar", valid)


def _uniform_disc(rng, r):
    rad = r * math.sqrt(rng.uniform())
    phi = rng.uniform(0, 2 * math.pi)
    return rad * math.cos(phi), rad * math.sin(phi)


def _log_uniform(rng, lo, hi):
    if hi <= lo:
        return float(lo)
    return math.exp(rng.uniform(math.log(lo), math.log(hi)))


class Augmenter:
    """Makes :class:`TrainPair` s from pair views with an :class:`AugmentConfig`."""

    def __init__(self, cfg: AugmentConfig | None = None):
        self.cfg = cfg or AugmentConfig()

    # -------------------------------------------------------------------------------- geometry
    def sample_geometry(self, rng: np.random.Generator, shape_a: tuple[int, int], crop: tuple[int, int]):
        """Random ``(T_a, R)`` for a crop of ``crop`` = (h, w) from an image A of ``shape_a``."""
        c = self.cfg
        h, w = crop
        ctr = ((w - 1) / 2.0, (h - 1) / 2.0)
        s = _log_uniform(rng, *c.zoom)
        k = int(rng.integers(4)) if c.rot90 else 0
        mx = -1.0 if rng.uniform() < c.mirror_prob else 1.0
        my = -1.0 if rng.uniform() < c.flip_prob else 1.0
        Ha, Wa = shape_a
        # crop centre in A: uniform, kept far enough inside A when A is larger than the crop
        half_x, half_y = 0.5 * s * (w if k % 2 == 0 else h), 0.5 * s * (h if k % 2 == 0 else w)
        lo_x, hi_x = (half_x - 0.5, Wa - 0.5 - half_x) if Wa > 2 * half_x else ((Wa - 1) / 2.0,) * 2
        lo_y, hi_y = (half_y - 0.5, Ha - 0.5 - half_y) if Ha > 2 * half_y else ((Ha - 1) / 2.0,) * 2
        cx, cy = rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)
        T_a = (G.translation(cx, cy) @ G.scaling(s) @ G.rotation(90.0 * k) @ G.scaling(mx, my)
               @ G.translation(-ctr[0], -ctr[1]))
        wide = rng.uniform() < c.rel_rotation_wide_prob
        deg = rng.uniform(-1, 1) * (c.rel_rotation_wide_deg if wide else c.rel_rotation_deg)
        rs = _log_uniform(rng, 1.0 / (1.0 + c.rel_scale), 1.0 + c.rel_scale)
        shift = _uniform_disc(rng, c.rel_shift_px)
        R = G.similarity(deg, rs, shift, ctr)
        if c.corner_jitter_px > 0:
            import cv2

            corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
            moved = G.apply(R, corners) + rng.uniform(-c.corner_jitter_px, c.corner_jitter_px, (4, 2))
            R = cv2.getPerspectiveTransform(corners.astype(np.float32), moved.astype(np.float32)).astype(np.float64)
        return T_a, R / R[2, 2]

    @staticmethod
    def _read_warped(reader, T: np.ndarray, crop: tuple[int, int], antialias: bool):
        """Read the window of ``reader`` that ``T`` (crop px -> reader px) needs and resample it."""
        h, w = crop
        corners = np.array([[-1, -1], [w, -1], [w, h], [-1, h]], np.float64)
        q = G.apply(T, corners)
        s = G.local_scale(T, ((w - 1) / 2.0, (h - 1) / 2.0))
        pad = 2 + (int(math.ceil(1.5 * s)) if s > 1.25 else 0)
        x0, y0 = int(math.floor(q[:, 0].min())) - pad, int(math.floor(q[:, 1].min())) - pad
        x1, y1 = int(math.ceil(q[:, 0].max())) + pad, int(math.ceil(q[:, 1].max())) + pad
        sh, sw = reader.shape
        x0, y0 = max(x0, -1), max(y0, -1)
        x1, y1 = min(x1, sw), min(y1, sh)
        if x1 <= x0 or y1 <= y0:
            return np.zeros(crop, np.float32), np.zeros(crop, bool)
        win, val = reader.read(y0, x0, y1 - y0 + 1, x1 - x0 + 1)
        Tl = G.translation(-x0, -y0) @ T
        img = G.warp_image(win, Tl, crop, antialias=antialias)
        vf = G.warp_image(val.astype(np.float32), Tl, crop, antialias=False)
        valid = vf > 0.999
        img[~valid] = 0.0
        return img, valid

    # -------------------------------------------------------------------------------- intensity
    def _intensity(self, x: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        c = self.cfg
        g = _log_uniform(rng, *c.gamma)
        x = np.clip(x, 0.0, 1.0) ** g
        x = (x - 0.5) * (1.0 + rng.uniform(-c.contrast, c.contrast)) + 0.5 + rng.uniform(-c.brightness, c.brightness)
        sd = rng.uniform(*c.noise_std)
        if sd > 0:
            x = x + rng.normal(0.0, sd, size=x.shape)
        x = np.clip(x, 0.0, 1.0).astype(np.float32)
        x[~valid] = 0.0
        return x

    def _mask_cells(self, n: int, rng: np.random.Generator) -> np.ndarray:
        c = self.cfg
        m = np.zeros(n, bool)
        if c.mask_prob > 0 and rng.uniform() < c.mask_prob and c.mask_fraction[1] > 0:
            lo, hi = c.mask_fraction
            # lo·N <= |M| <= hi·N exactly, as in the paper's 0.2N <= |M| <= 0.4N
            k = int(np.clip(round(rng.uniform(lo, hi) * n), math.ceil(lo * n - 1e-9), math.floor(hi * n + 1e-9)))
            m[rng.choice(n, size=k, replace=False)] = True
        return m

    @staticmethod
    def _fill_cells(img: np.ndarray, masked: np.ndarray, fill: float) -> None:
        h, w = img.shape
        v = img.reshape(h // PATCH, PATCH, w // PATCH, PATCH)
        mm = masked.reshape(h // PATCH, w // PATCH)
        v.transpose(0, 2, 1, 3)[mm] = fill

    # -------------------------------------------------------------------------------- main entry
    def make_pair(self, view, rng: np.random.Generator, crop: tuple[int, int],
                  modalities: tuple[str, str] | None = None, simulate: str = "",
                  geometry: tuple[np.ndarray, np.ndarray] | None = None) -> TrainPair:
        """One augmented pair from ``view`` (a PairView). ``crop`` (h, w) must be multiples of 8.

        ``modalities``: labels of the output (default: the view's); ``simulate``: sides ("a", "b")
        turned into simulated SAR; ``geometry``: fixed ``(T_a, R)`` instead of random ones.
        """
        c = self.cfg
        h, w = int(crop[0]), int(crop[1])
        if h % PATCH or w % PATCH:
            raise ConfigError(f"crop size {crop} must be a multiple of {PATCH}")
        hw_c = (h // PATCH, w // PATCH)
        n = hw_c[0] * hw_c[1]
        best = None
        tries = 1 if geometry is not None else max(1, c.retries)
        for _ in range(tries):
            T_a, R = geometry if geometry is not None else self.sample_geometry(rng, view.a.shape, (h, w))
            if view.H_ab is not None:
                T_b = view.H_ab @ T_a @ np.linalg.inv(R)
            else:  # relative geometry only: no exact R exists, sample B with the same crop map
                T_b = T_a.copy()
            img0, val0 = self._read_warped(view.a, T_a, (h, w), c.antialias)
            img1, val1 = self._read_warped(view.b, T_b, (h, w), c.antialias)
            cv0 = cell_fraction(val0) >= c.min_cell_valid
            cv1 = cell_fraction(val1) >= c.min_cell_valid
            if view.H_ab is not None:
                gt_j, pts1 = coarse_gt_indices(R, (h, w), (h, w), cv0, cv1, val1)
                nm = int((gt_j >= 0).sum())
            else:
                gt_j, pts1, nm = np.full(n, -1, np.int64), np.full((n, 2), np.nan), int(cv0.sum())
            cand = (T_a, R, T_b, img0, val0, img1, val1, cv0, cv1, gt_j, pts1)
            if best is None or nm > best[0]:
                best = (nm, cand)
            if nm >= c.min_matches:
                break
        _, (T_a, R, T_b, img0, val0, img1, val1, cv0, cv1, gt_j, pts1) = best
        mods = tuple(modalities or view.modalities)
        raw = view.modalities
        # the SAR simulation draws from its own generator (one seed always taken), so that switching it
        # on or off leaves every other augmentation of the pair unchanged
        sim_rng = np.random.default_rng(int(rng.integers(2**62)))
        if c.normalize:
            img0 = normalize(img0, raw[0], val0)
            img1 = normalize(img1, raw[1], val1)
            if "a" in simulate:
                img0 = simulate_sar(img0, val0, sim_rng, c.sar_looks)
            if "b" in simulate:
                img1 = simulate_sar(img1, val1, sim_rng, c.sar_looks)
            img0 = self._intensity(img0, val0, rng)
            img1 = self._intensity(img1, val1, rng)
        m0 = self._mask_cells(n, rng)
        m1 = self._mask_cells(n, rng)
        if m0.any() or m1.any():
            self._fill_cells(img0, m0, c.mask_fill)
            self._fill_cells(img1, m1, c.mask_fill)
            if view.H_ab is not None:
                gt_j, pts1 = coarse_gt_indices(R, (h, w), (h, w), cv0 & ~m0, cv1 & ~m1, val1)
        F01 = None
        if view.H_ab is None and getattr(view, "F_ab", None) is not None:
            # x_b^T F x_a = 0 with x_a = T_a p, x_b = T_b q  =>  q^T (T_b^T F T_a) p = 0
            F01 = T_b.T @ view.F_ab @ T_a
        return TrainPair(
            image0=np.ascontiguousarray(img0, np.float32), image1=np.ascontiguousarray(img1, np.float32),
            valid0=val0, valid1=val1, cells_valid0=cv0, cells_valid1=cv1, masked0=m0, masked1=m1,
            gt_j=gt_j, pts1=pts1, H_01=(R if view.H_ab is not None else None), modalities=mods,
            source=view.name, F_01=F01, meta={"T_a": T_a, "T_b": T_b},
        )

