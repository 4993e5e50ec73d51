"""Evaluation pair sets with ground truth.

Every pair is an :class:`EvalPair`: ``image0``, ``image1`` (numpy arrays), ``H_gt`` (3×3, maps image0
pixels to image1 pixels), ``modalities`` (of image0, image1) and boolean validity masks. Pixel
convention: x = column, y = row, 0-based pixel centres (the same as OpenCV's warp functions).

Sets (all deterministic for a given seed; nothing here is trained on):

``srif-published``
    SRIF validation pairs (141-160 of every category) as they are: image0 = ``pair<i>_1.jpg``, image1 =
    ``pair<i>_2.jpg``, ``H_gt`` = the published affine (rotations up to 90°, scales 0.5-2 in
    Optical-Optical). mask1 marks the black rotation borders (near-black pixels connected to the frame).
``srif-product``
    The same pairs re-warped with their own ground truth so that only a small random similarity S is
    left (≤ 5° rotation, ≤ 5 % scale, ≤ 30 px shift): image1' = image2 resampled at A·S⁻¹, i.e.
    ``image1'(S p) = image2(A p)`` shows the content of image0 at p, and ``H_gt = S`` (after both are
    cropped to the bounding box of image1''s valid area: ``H_gt = T(-o)·S·T(o)``). This is the regime
    of a product whose inputs are roughly georeferenced. Optical-Map pairs are pixel-aligned
    (identity ground truth) in SRIF, so they are only meaningful in this regime.
``same-grid``
    Co-registered georeferenced pairs from the shared data, cut from their validation regions and
    warped by a small random homography H (similarity ≤ 5°, ≤ 5 %, ≤ 15 px shift, plus corner jitter
    ≤ 2 px): ``image1(H p) = B(p)`` where image0 = A. Validation regions (never trained on):
    Sen1Floods11 bottom quarter of rows; BigEarthNet: the last S1 patch alphabetically
    (``S1A_IW_GRDH_1SDV_20180204T043253_35VPK_57_38`` and its S2 patch); both SEN12MS-CR
    (``more/glfcr_sen12mscr``) samples; Landsat-8 (``small_full_data_cloudy``) bottom 20 % of rows.
    Because the validation strips are short, crops are the strip height (120-128 rows) by 256-320
    columns; BigEarthNet patches are used whole (120×120).
``same-grid-published``
    The same crops warped as SRIF's published pairs are: a similarity about the crop's centre with a
    rotation of 1-90° (either sense), scale 1 ± 5 % and a shift ≤ 30 px, image1 on the bounding box of
    the warped crop (samples outside the source strip are invalid, like SRIF's black borders). The
    truth is exact, so this is the published regime's Optical-SAR measure where SRIF's own Optical-SAR
    truth is unusable; score it with the rotation search. Not part of ``all``.

``scene-disjoint``
    Whole scenes that no recipe with ``data.holdout: scene-disjoint`` trains on (the split of
    :mod:`ufm_coreg.datasets`, ``SCENE_SPLIT``), each pair in the product regime: image1 resampled
    onto image0 by the pair's truth, then moved by a small random similarity S (≤ 5°, ≤ 5 %, ≤ 30 px;
    ``H_gt = S``, image1 cut to its valid bounding box). Categories: ``S1-S2 (Volkov Texas)``
    (Sentinel-2 RGB as grey ↔ Sentinel-1 VH, 512², the pairs whose residual estimate the folder's
    diagnostics accept, that offset taken as their truth: ``consistent`` and ``agree_only``, 29 of
    31), ``S1-S2 (Sen1Floods11)`` (the whole chip, S2 red ↔ S1 VV), ``S1-S2 (BigEarthNet)`` (the two
    held-out patches, B04 ↔ VV, 120²), SRIF Optical-Infrared, -Depth, -Map, -Optical and Nighttime
    pairs 141-160 (the ``srif-product`` pairs themselves, same warps; not Optical-SAR, whose truth
    does not describe its images) and ``Thermal-Visible (TNO)`` (the held-out TNO scenes, their
    publisher's registration as truth). Not part of ``all``.

Images are read lazily: a set is a list of :class:`PairSpec`, and ``spec.load()`` builds the pair.
"""
from __future__ import annotations

import json
import logging
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = [
    "EvalPair",
    "PairSpec",
    "PAIR_SETS",
    "EXTRA_SETS",
    "published_similarity",
    "make_pair_set",
    "srif_published_pairs",
    "srif_product_pairs",
    "same_grid_pairs",
    "scene_disjoint_pairs",
    "SCENE_DISJOINT_SRIF",
    "random_similarity",
    "random_homography",
    "rewarp_to_small_similarity",
    "warp_with_homography",
    "warp_crop",
    "crop_pair",
    "border_mask",
    "translation",
    "pair_rng",
]

log = logging.getLogger(__name__)

PAIR_SETS = ("srif-product", "srif-published", "same-grid")  # the sets of ``all``
EXTRA_SETS = ("same-grid-published", "scene-disjoint")
PUBLISHED_ROTATION_DEG = (1.0, 90.0)


@dataclass
class EvalPair:
    """One evaluation pair. ``H_gt`` maps image0 pixels (x, y) to image1 pixels."""

    set_name: str
    category: str
    id: str
    image0: np.ndarray
    image1: np.ndarray
    H_gt: np.ndarray
    modalities: tuple[str, str]
    mask0: np.ndarray | None = None
    mask1: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


@dataclass
class PairSpec:
    """A pair not yet read from disk: ``load()`` returns the :class:`EvalPair`."""

    set_name: str
    category: str
    id: str
    modalities: tuple[str, str]
    loader: Callable[[], EvalPair]

    def load(self) -> EvalPair:
        return self.loader()


# --------------------------------------------------------------------------------------- geometry
def translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def pair_rng(seed: int, *keys) -> np.random.Generator:
    """A generator fixed by ``seed`` and the pair's identity (stable across runs and platforms)."""
    return np.random.default_rng([int(seed), zlib.crc32("/".join(map(str, keys)).encode())])


def random_similarity(
    rng: np.random.Generator,
    center: tuple[float, float],
    max_rot_deg: float = 5.0,
    max_scale: float = 0.05,
    max_shift: float = 30.0,
) -> np.ndarray:
    """3×3 similarity about ``center`` (x, y): rotation in ±max_rot_deg, scale in 1 ± max_scale, then
    a shift of length ≤ max_shift in a uniformly random direction."""
    th = math.radians(rng.uniform(-max_rot_deg, max_rot_deg))
    return _similarity(rng, th, center, max_scale, max_shift)


def _similarity(rng: np.random.Generator, th: float, center, max_scale: float, max_shift: float) -> np.ndarray:
    """The rotation ``th`` (radians) about ``center``, a scale drawn in 1 ± max_scale, then a shift of
    length ≤ max_shift in a uniformly random direction (drawn in this order)."""
    s = 1.0 + rng.uniform(-max_scale, max_scale)
    r = max_shift * math.sqrt(rng.uniform(0.0, 1.0))
    phi = rng.uniform(0.0, 2 * math.pi)
    cx, cy = center
    R = np.array([[s * math.cos(th), -s * math.sin(th), 0.0], [s * math.sin(th), s * math.cos(th), 0.0], [0, 0, 1.0]])
    return translation(cx + r * math.cos(phi), cy + r * math.sin(phi)) @ R @ translation(-cx, -cy)


def published_similarity(
    rng: np.random.Generator,
    center: tuple[float, float],
    rot_deg: tuple[float, float] = PUBLISHED_ROTATION_DEG,
    max_scale: float = 0.05,
    max_shift: float = 30.0,
) -> np.ndarray:
    """3×3 similarity about ``center`` as SRIF's published warps are: a rotation whose magnitude is
    uniform in ``rot_deg`` (sense random), scale in 1 ± max_scale, a shift of length ≤ max_shift."""
    th = math.radians(rng.uniform(*rot_deg)) * (1.0 if rng.uniform() < 0.5 else -1.0)
    return _similarity(rng, th, center, max_scale, max_shift)


def random_homography(
    rng: np.random.Generator,
    shape: tuple[int, int],
    max_rot_deg: float = 5.0,
    max_scale: float = 0.05,
    max_shift: float = 15.0,
    max_corner_jitter: float = 2.0,
) -> np.ndarray:
    """A small homography for an image of shape (h, w): a :func:`random_similarity` about the centre
    followed by moving each mapped corner by ≤ max_corner_jitter px."""
    import cv2

    h, w = shape[:2]
    S = random_similarity(rng, ((w - 1) / 2, (h - 1) / 2), max_rot_deg, max_scale, max_shift)
    if max_corner_jitter <= 0:
        return S
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    cs = (np.c_[c, np.ones(4)] @ S.T)[:, :2]
    cj = cs + rng.uniform(-max_corner_jitter, max_corner_jitter, size=(4, 2))
    return cv2.getPerspectiveTransform(c.astype(np.float32), cj.astype(np.float32)).astype(np.float64)


def warp_with_homography(
    src: np.ndarray,
    M: np.ndarray,
    out_shape: tuple[int, int],
    src_valid: np.ndarray | None = None,
    interpolation: str = "linear",
) -> tuple[np.ndarray, np.ndarray]:
    """Resample ``src`` so that ``out(q) = src(M q)`` for every output pixel q (M: out px -> src px).

    Returns ``(out, valid)``: ``valid`` is True where the sample falls inside ``src`` (and inside
    ``src_valid``, nearest neighbour); invalid output pixels are 0. Works for any dtype OpenCV remaps
    (uint8, uint16, int16, float32, float64) and for H×W×C arrays with C ≤ 4.
    """
    import cv2

    h, w = int(out_shape[0]), int(out_shape[1])
    flags = (cv2.INTER_LINEAR if interpolation == "linear" else cv2.INTER_NEAREST) | cv2.WARP_INVERSE_MAP
    srcf = np.asarray(src)
    if srcf.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        srcf = srcf.astype(np.float32)
    finite = np.isfinite(srcf) if srcf.dtype.kind == "f" else np.ones(srcf.shape, bool)
    if finite.ndim == 3:
        finite = finite.all(axis=2)
    if src_valid is not None:
        finite &= np.asarray(src_valid, bool)
    if srcf.dtype.kind == "f":
        srcf = np.where(np.isfinite(srcf), srcf, 0).astype(srcf.dtype)
    M = np.asarray(M, np.float64)
    out = cv2.warpPerspective(srcf, M, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # a pixel is valid when all its bilinear neighbours are: warp the validity with the same map and
    # require (almost) full weight
    vf = cv2.warpPerspective(finite.astype(np.float32), M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid = vf > 0.999
    out = np.asarray(out)
    out[~valid] = 0
    return out, valid


def warp_crop(src: np.ndarray, offset: tuple[int, int], H: np.ndarray, out_shape: tuple[int, int],
              src_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The warped partner of a crop: image0 = ``src[oy:oy+h, ox:ox+w]`` (of a co-registered band A),
    image1 = this output with ``image1(H p) = src(p + o)``, i.e. ``image1(q) = src(o + H⁻¹ q)``.
    Samples come from the whole of ``src`` (never from outside it), so ``H_gt = H``."""
    ox, oy = offset
    return warp_with_homography(src, translation(ox, oy) @ np.linalg.inv(H), out_shape, src_valid=src_valid)


def border_mask(image: np.ndarray, threshold: int = 10, grow: int = 2) -> np.ndarray:
    """Valid mask of an image with black fill borders (as rotated SRIF images have): False on
    near-black pixels (≤ threshold) connected to the image frame, grown by ``grow`` pixels."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = img.max(axis=2)
    dark = (img <= threshold).astype(np.uint8)
    n, labels = cv2.connectedComponents(dark, connectivity=4)
    edge = np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    edge = edge[edge > 0]
    invalid = np.isin(labels, edge) & (dark > 0)
    if grow > 0 and invalid.any():
        k = 2 * grow + 1
        invalid = cv2.dilate(invalid.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    return ~invalid


def crop_pair(pair: EvalPair, bbox: tuple[int, int, int, int]) -> EvalPair:
    """Crop both images to the same window ``(x0, y0, x1, y1)`` (exclusive end) and update ``H_gt``:
    ``H' = T(-o)·H·T(o)`` with o = (x0, y0)."""
    x0, y0, x1, y1 = bbox
    T = translation(x0, y0)
    H = np.linalg.inv(T) @ pair.H_gt @ T

    def c(a):
        return None if a is None else a[y0:y1, x0:x1].copy()

    meta = dict(pair.meta, crop=[int(x0), int(y0), int(x1), int(y1)])
    return EvalPair(pair.set_name, pair.category, pair.id, c(pair.image0), c(pair.image1), H / H[2, 2],
                    pair.modalities, c(pair.mask0), c(pair.mask1), meta)


def rewarp_to_small_similarity(
    image1: np.ndarray,
    image2: np.ndarray,
    A: np.ndarray,
    S: np.ndarray,
    mask2: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Product-regime re-warp of an SRIF-style pair.

    ``A`` (2×3 or 3×3) maps image1 pixels to image2 pixels; ``S`` (3×3) is the small similarity to
    leave. Returns ``(image2', valid)`` on image1's grid with ``image2'(S p) = image2(A p)``: the
    output is sampled at ``A·S⁻¹ q``, so ``H_gt = S`` maps image1 pixels to image2' pixels.
    """
    A3 = np.asarray(A, np.float64)
    if A3.shape == (2, 3):
        A3 = np.vstack([A3, [0.0, 0.0, 1.0]])
    M = A3 @ np.linalg.inv(S)
    return warp_with_homography(image2, M, image1.shape[:2], src_valid=mask2)


def _valid_bbox(valid: np.ndarray, margin: int = 0) -> tuple[int, int, int, int] | None:
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if not len(rows):
        return None
    h, w = valid.shape
    return (max(int(cols[0]) - margin, 0), max(int(rows[0]) - margin, 0),
            min(int(cols[-1]) + 1 + margin, w), min(int(rows[-1]) + 1 + margin, h))


# --------------------------------------------------------------------------------------- SRIF sets
def _srif_split(root, categories, limit, split: str = "val"):
    from ..datasets import srif_pairs, srif_split

    return _limit_per_category(srif_split(srif_pairs(root, categories), split), limit)


def _limit_per_category(items: list, limit: int | None) -> list:
    """The first ``limit`` items of each ``.category`` (all of them when ``limit`` is None), in order."""
    if limit is None:
        return items
    out, seen = [], {}
    for it in items:
        if seen.get(it.category, 0) < limit:
            out.append(it)
            seen[it.category] = seen.get(it.category, 0) + 1
    return out


def srif_published_pairs(root=None, categories=None, limit: int | None = None, masks: bool = True) -> list[PairSpec]:
    """SRIF validation pairs as published (``limit``: at most this many per category)."""

    def load(p):
        im1, im2 = p.load()
        return EvalPair("srif-published", p.category, str(p.index), im1, im2, p.H, tuple(p.modalities),
                        border_mask(im1) if masks else None, border_mask(im2) if masks else None,
                        {"source": f"srif/{p.category}/pair{p.index}"})

    return [PairSpec("srif-published", p.category, str(p.index), tuple(p.modalities), (lambda p=p: load(p)))
            for p in _srif_split(root, categories, limit)]


def srif_product_pairs(root=None, categories=None, limit: int | None = None, seed: int = 0,
                       max_rot_deg: float = 5.0, max_scale: float = 0.05, max_shift: float = 30.0,
                       split: str = "val", set_name: str = "srif-product") -> list[PairSpec]:
    """SRIF validation pairs re-warped so that only a small random similarity is left (see module doc);
    ``split="train"`` gives the training pairs the same way (for audits of the truth, never scores);
    ``set_name``: the set the pairs say they belong to (the warps do not depend on it)."""

    def load(p):
        im1, im2 = p.load()
        rng = pair_rng(seed, "srif-product", p.category, p.index)
        h, w = im1.shape[:2]
        S = random_similarity(rng, ((w - 1) / 2, (h - 1) / 2), max_rot_deg, max_scale, max_shift)
        warped, valid = rewarp_to_small_similarity(im1, im2, p.A, S, border_mask(im2))
        pair = EvalPair(set_name, p.category, str(p.index), im1, warped, S, tuple(p.modalities),
                        border_mask(im1), valid,
                        {"source": f"srif/{p.category}/pair{p.index}", "S": S.tolist(),
                         "files": [str(p.path1), str(p.path2)]})
        bbox = _valid_bbox(valid)
        if bbox is not None and (bbox[2] - bbox[0] < w or bbox[3] - bbox[1] < h):
            pair = crop_pair(pair, bbox)
        return pair

    return [PairSpec(set_name, p.category, str(p.index), tuple(p.modalities), (lambda p=p: load(p)))
            for p in _srif_split(root, categories, limit, split)]


# --------------------------------------------------------------------------------------- same-grid
def _read_band(path: Path, band: int, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One band (1-based) as float32 and its valid mask (finite, not nodata)."""
    import rasterio

    with rasterio.open(path) as ds:
        a = ds.read(band).astype(np.float32)
        nodata = ds.nodata
    if rows is not None:
        a = a[rows]
    valid = np.isfinite(a)
    if nodata is not None and np.isfinite(nodata):
        valid &= a != nodata
    return a, valid


@dataclass
class _GridSource:
    category: str
    id: str
    modalities: tuple[str, str]
    path0: Path
    band0: int
    path1: Path
    band1: int
    row_fraction: tuple[float, float]  # validation rows as fractions of the height
    crop_w: int | None  # None: the whole width
    n_crops: int
    zero_is_nodata: tuple[bool, bool] = (False, False)


def _same_grid_sources(root: Path) -> list[_GridSource]:
    out: list[_GridSource] = []
    sf = root / "s1s2" / "sen1floods11"
    s1 = sorted((sf / "S1").glob("*.tif")) if (sf / "S1").is_dir() else []
    for p in s1:
        p2 = sf / "S2" / p.name.replace("S1Hand", "S2Hand")
        if p2.exists():
            # S1 band 1 = VV (dB); S2 L1C band 4 = B4 (red)
            out.append(_GridSource("SAR-Optical (S1 VV / S2 red)", f"sen1floods11/{p.stem}", ("optical", "sar"),
                                   p2, 4, p, 1, (0.75, 1.0), 256, 2))
    be = root / "s1s2" / "bigearthnet"
    s1dirs = sorted((be / "BigEarthNet-S1-Example").glob("S1*")) if be.is_dir() else []
    if s1dirs:
        d = s1dirs[-1]  # the last patch alphabetically is the validation pair (documented above)
        meta = json.loads(next(d.glob("*_labels_metadata.json")).read_text())
        s2 = be / "BigEarthNet-S2-Example" / meta["corresponding_s2_patch"]
        red = next(s2.glob("*_B04.tif"), None)
        vv = next(d.glob("*_VV.tif"), None)
        if red is not None and vv is not None:
            out.append(_GridSource("SAR-Optical (S1 VV / S2 red)", f"bigearthnet/{d.name}", ("optical", "sar"),
                                   red, 1, vv, 1, (0.0, 1.0), None, 1))
    gl = root / "more" / "glfcr_sen12mscr"
    for p in sorted((gl / "s1").glob("*.tif")) if (gl / "s1").is_dir() else []:
        p2 = gl / "s2_cloudfree" / p.name
        if p2.exists():
            out.append(_GridSource("SAR-Optical (S1 VV / S2 red)", f"sen12mscr/{p.stem}", ("optical", "sar"),
                                   p2, 4, p, 1, (0.0, 1.0), None, 1, (True, True)))
    l8 = root / "landsat8_sentinel2" / "landsat8" / "small_full_data_cloudy"
    red = l8 / "l8_B4.tif"
    if red.exists():
        for band, mod, cat in (("B5", "nir", "Red-NIR (L8 B4/B5)"), ("B6", "swir", "Red-SWIR (L8 B4/B6)"),
                               ("B7", "swir", "Red-SWIR (L8 B4/B7)"), ("B10", "thermal", "Red-Thermal (L8 B4/B10)")):
            other = l8 / f"l8_{band}.tif"
            if other.exists():
                out.append(_GridSource(cat, f"landsat8/B4-{band}", ("optical", mod), red, 1, other, 1,
                                       (0.8, 1.0), 300, 2))
    return out


def _grid_pairs(src: _GridSource, seed: int, published: bool = False) -> list[PairSpec]:
    set_name = "same-grid-published" if published else "same-grid"
    specs = []
    for k in range(src.n_crops):
        pid = f"{src.id}#{k}"

        def load(k=k, pid=pid):
            import rasterio

            with rasterio.open(src.path0) as ds:
                H_full, W_full = ds.height, ds.width
            r0, r1 = int(round(src.row_fraction[0] * H_full)), int(round(src.row_fraction[1] * H_full))
            rows = slice(r0, r1)
            a, va = _read_band(src.path0, src.band0, rows)
            b, vb = _read_band(src.path1, src.band1, rows)
            if src.zero_is_nodata[0]:
                va &= a != 0
            if src.zero_is_nodata[1]:
                vb &= b != 0
            h, W = a.shape
            cw = W if src.crop_w is None else min(src.crop_w, W)
            # crops spread evenly over the strip's width
            x0 = 0 if src.n_crops == 1 else int(round(k * (W - cw) / (src.n_crops - 1)))
            rng = pair_rng(seed, set_name, pid)
            img0, m0 = a[:, x0:x0 + cw].copy(), va[:, x0:x0 + cw].copy()
            if published:
                from ..geo.homography import apply_homography
                from .metrics import image_corners

                S = published_similarity(rng, ((cw - 1) / 2, (h - 1) / 2))
                corners = apply_homography(S, image_corners((h, cw)))
                lo, hi = np.floor(corners.min(axis=0)), np.ceil(corners.max(axis=0))
                H = translation(-lo[0], -lo[1]) @ S
                out_shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
            else:
                H = random_homography(rng, (h, cw))
                out_shape = (h, cw)
            img1, m1 = warp_crop(b, (x0, 0), H, out_shape, vb)
            meta = {"source": f"{src.path0.name}[band {src.band0}] / {src.path1.name}[band {src.band1}]",
                    "rows": [r0, r1], "x0": x0}
            return EvalPair(set_name, src.category, pid, img0, img1, H, src.modalities, m0, m1, meta)

        specs.append(PairSpec(set_name, src.category, pid, src.modalities, load))
    return specs


def same_grid_pairs(root=None, limit: int | None = None, seed: int = 0, published: bool = False) -> list[PairSpec]:
    """Co-registered georeferenced pairs warped by a small known homography, or with ``published`` by
    a similarity of SRIF's published range (see module doc)."""
    from ..datasets import data_root

    root = Path(root) if root is not None else data_root(required=True)
    specs: list[PairSpec] = []
    for src in _same_grid_sources(root):
        specs += _grid_pairs(src, seed, published)
    if limit is not None:
        out, seen = [], {}
        for s in specs:
            if seen.get(s.category, 0) < limit:
                out.append(s)
                seen[s.category] = seen.get(s.category, 0) + 1
        specs = out
    return specs


# ---------------------------------------------------------------------------------- scene-disjoint
#: the SRIF categories of the scene-disjoint set (Optical-SAR's truth does not describe its images)
SCENE_DISJOINT_SRIF = ("Optical-Infrared", "Optical-Depth", "Optical-Map", "Optical-Optical", "Nighttime")
SCENE_VOLKOV = "S1-S2 (Volkov Texas)"
SCENE_SEN1FLOODS11 = "S1-S2 (Sen1Floods11)"
SCENE_BIGEARTHNET = "S1-S2 (BigEarthNet)"
SCENE_TNO = "Thermal-Visible (TNO)"


def product_pair(set_name: str, category: str, pid: str, image0, mask0, source1, valid1, H_truth, modalities,
                 seed: int, meta: dict | None = None) -> EvalPair:
    """A pair in the product regime (``meta["files"]``: the files it was read from): ``source1``
    (image1's raster, ``H_truth`` mapping image0 px to its px) resampled onto image0's grid and moved by a random similarity S (≤ 5°, ≤ 5 %, ≤ 30 px, drawn
    from ``seed`` and the pair's identity): ``image1(S p) = source1(H_truth p)``, ``H_gt = S``; image1
    is cut to the bounding box of its valid pixels."""
    h, w = np.shape(image0)[:2]
    S = random_similarity(pair_rng(seed, set_name, category, pid), ((w - 1) / 2, (h - 1) / 2))
    img1, m1 = warp_with_homography(source1, np.asarray(H_truth, np.float64) @ np.linalg.inv(S), (h, w),
                                    src_valid=valid1)
    pair = EvalPair(set_name, category, pid, image0, img1, S, tuple(modalities), mask0, m1,
                    dict(meta or {}, S=S.tolist()))
    bbox = _valid_bbox(m1)
    if bbox is not None and (bbox[2] - bbox[0] < w or bbox[3] - bbox[1] < h):
        pair = crop_pair(pair, bbox)
    return pair


def _grey(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"cannot read {path}")
    return img


def scene_disjoint_pairs(root=None, limit: int | None = None, seed: int = 0, categories=None) -> list[PairSpec]:
    """The ``scene-disjoint`` set (see module doc); ``limit``: at most this many pairs per category,
    ``categories``: the category names to keep."""
    from .. import datasets as D

    root = Path(root) if root is not None else D.data_root(required=True)
    name = "scene-disjoint"
    specs: list[PairSpec] = []

    for p in D.volkov_pairs(root, (D.VOLKOV_VAL_REGION,)):
        if p.offset is None:
            continue

        def load(p=p):
            opt, sar = _grey(p.opt_path), _grey(p.sar_path)
            return product_pair(name, SCENE_VOLKOV, p.id, opt, None, sar, None, p.H, ("optical", "sar"), seed,
                                {"source": f"volkov_s1s2_manual/{p.id}", "flag": p.flag, "offset": list(p.offset),
                                 "files": [str(p.opt_path), str(p.sar_path)]})

        specs.append(PairSpec(name, SCENE_VOLKOV, p.id, ("optical", "sar"), load))

    sf = root / "s1s2" / "sen1floods11"
    for s1 in sorted((sf / "S1").glob("*.tif")) if (sf / "S1").is_dir() else []:
        s2 = sf / "S2" / s1.name.replace("S1Hand", "S2Hand")
        if not s2.exists():
            continue

        def load(s1=s1, s2=s2):
            red, vr = _read_band(s2, 4)
            vr &= red != 0
            vv, vs = _read_band(s1, 1)
            return product_pair(name, SCENE_SEN1FLOODS11, s1.stem, red, vr, vv, vs, np.eye(3), ("optical", "sar"),
                                seed, {"source": f"{s2.name}[band 4] / {s1.name}[band 1]", "files": [str(s2), str(s1)]})

        specs.append(PairSpec(name, SCENE_SEN1FLOODS11, s1.stem, ("optical", "sar"), load))

    if (root / "s1s2" / "bigearthnet").is_dir():
        for d1, d2 in D.bigearthnet_patches(root, "val"):
            red, vv = next(d2.glob("*_B04.tif"), None), next(d1.glob("*_VV.tif"), None)
            if red is None or vv is None:
                continue

            def load(red=red, vv=vv, pid=d1.name):
                a, va = _read_band(red, 1)
                b, vb = _read_band(vv, 1)
                return product_pair(name, SCENE_BIGEARTHNET, pid, a, va, b, vb, np.eye(3), ("optical", "sar"), seed,
                                    {"source": f"{red.name} / {vv.name}", "files": [str(red), str(vv)]})

            specs.append(PairSpec(name, SCENE_BIGEARTHNET, d1.name, ("optical", "sar"), load))

    srif_cats = [c for c in SCENE_DISJOINT_SRIF if not categories or c in categories]
    if srif_cats:
        specs += srif_product_pairs(root, srif_cats, None, seed, set_name=name)

    for p in D.tno_pairs(root, D.TNO_VAL_SCENES):
        def load(p=p):
            vis, ir = _grey(p.vis_path), _grey(p.ir_path)
            return product_pair(name, SCENE_TNO, p.id, vis, None, ir, None, np.eye(3), ("optical", "thermal"), seed,
                                {"source": f"tno_ir_vis/{p.id}", "scene": p.scene,
                                 "files": [str(p.vis_path), str(p.ir_path)]})

        specs.append(PairSpec(name, SCENE_TNO, p.id, ("optical", "thermal"), load))

    if categories:
        specs = [s for s in specs if s.category in categories]
    return _limit_per_category(specs, limit)


def make_pair_set(name: str, root=None, limit: int | None = None, seed: int = 0, categories=None) -> list[PairSpec]:
    """Pair set by name: ``srif-product``, ``srif-published``, ``same-grid``, ``same-grid-published``,
    ``scene-disjoint`` or ``all`` (the first three).
    ``limit``: at most this many pairs per category; ``categories``: category names to keep (SRIF
    categories, or same-grid ones such as ``"SAR-Optical (S1 VV / S2 red)"``)."""
    from ..errors import ConfigError

    if name == "all":
        return sum((make_pair_set(n, root, limit, seed, categories) for n in PAIR_SETS), [])
    if name == "srif-product":
        return srif_product_pairs(root, categories, limit, seed)
    if name == "srif-published":
        return srif_published_pairs(root, categories, limit)
    if name == "scene-disjoint":
        return scene_disjoint_pairs(root, limit, seed, categories)
    if name in ("same-grid", "same-grid-published"):
        specs = same_grid_pairs(root, limit, seed, published=name == "same-grid-published")
        return [s for s in specs if s.category in categories] if categories else specs
    raise ConfigError(f"unknown evaluation set {name!r}; use one of {', '.join(PAIR_SETS + EXTRA_SETS)} or all")
