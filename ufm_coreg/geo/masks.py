"""Masks: areas that must never produce GCPs (clouds, cloud shadows, water, user masks).

Sources, per side (moving / reference), all optional and combined (a pixel is usable only when every
source says so):

- **mask file** (``moving_mask`` / ``reference_mask``): any raster GDAL reads, in any CRS; pixel value
  **0 = masked (invalid), any other value = valid**. It is read onto the work grid with nearest
  neighbour. Pixels outside the file's footprint, and its nodata pixels, are *not* masked (the file
  only removes what it marks).
- **QA band** (``moving_qa`` + ``moving_qa_type``): the quality band a product carries, decoded
  into the classes of :data:`QA_CLASSES`; the classes listed in ``qa_classes`` are masked, and
  ``fill`` always is. See :data:`QA_TYPES` for the layouts (with their sources).
- **built-in cloud/water screen** (``cloud_screen``): for optical data without a QA band. It works on
  the band being matched: clouds = pixels brighter than the scene median + ``cloud_screen_k`` robust
  sigmas (1.4826·MAD of a decimated read of the whole overlap) after a σ = 1.5 px Gaussian; water (NIR
  and SWIR bands only) = pixels darker than the median − ``water_screen_k`` robust sigmas with a low
  local texture. Limits (measured on the Landsat-8 scene of the shared data against its BQA): on
  red/blue bands it finds ~91–97 % of the BQA cloud pixels with ~9–10 % false alarms; on NIR/SWIR
  bands only ~60 %, because vegetation and bare soil are as bright as thin clouds there. It flags
  the brightest ~15 % of a cloud-free scene too (fewer GCPs, no harm), ignores cloud shadows, and
  cannot tell snow, sand or roofs from clouds. Use a QA band when the product has one.
  By default (``cloud_screen="auto"``) it runs on a pair of reflective bands (optical, NIR, SWIR,
  pan) when neither side has a QA band or mask file and the pair shows clouds
  (:func:`cloud_evidence`): at least :data:`AUTO_CLOUD_FRACTION` of the overlap bright in both
  bands (clouds are white; a clear scene's bright areas differ between bands), **and** those bright
  areas moving against the ground between the bands by at least :data:`AUTO_CLOUD_MOTION_PX`
  (a band sees a cloud a moment later and from another angle; bright ground, and two images of the
  same content, move with the rest of the scene). The motion is measured on the ≤ 1024-px
  decimated read and must also exceed :data:`_EVIDENCE_MIN_DECIMATED_PX` of its pixels (the
  measurement's noise): on a scene ``f`` times larger than 1024 px a parallax under ``0.2·f`` work
  pixels goes unseen and the screen stays off. Against a thermal side it runs on the reflective
  band when at least :data:`AUTO_CLOUD_FRACTION` of the overlap is bright there and cold in the
  thermal band (:func:`cold_cloud_evidence`), and on the thermal band its cold pixels (median −
  ``cloud_screen_k`` robust sigmas: clouds are cold there); the engine then matches the pair by masked
  correlation over the pixels clear in both (:func:`ufm_coreg.matching.structural.screened_correlation`).
  Never against a SAR side (on the 120-px BigEarthNet patches it masked about a third of the
  Sentinel-2 side, bright fields grown by the buffer, and the pair-level search's dense templates
  lost their valid windows).

Every invalid area is grown by ``mask_buffer_px`` work pixels (cloud edges carry the strongest
gradients, and their parallax is what biases a fit).

:func:`build_work_masks` writes one uint8 GeoTIFF per masked side **on the work grid** (1 = valid,
0 = masked), block by block, into a temporary folder of the calling process; every tile task carries
its own window of it as a :class:`MaskWindow` (zlib-compressed bits, ~1 bit per pixel before
compression), so workers on other machines (Dask) need no access to that folder; the engine drops
any GCP that falls on a masked pixel (:func:`valid_at`).
"""
from __future__ import annotations

import logging
import math
import os
import re
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import ConfigError, InputError
from ..modalities import modalities_with

log = logging.getLogger(__name__)

__all__ = [
    "QA_TYPES",
    "QA_CLASSES",
    "MaskConfig",
    "decode_qa",
    "guess_qa_type",
    "landsat_bqa_collection",
    "cloud_screen",
    "screen_stats",
    "cloud_pair_fraction",
    "cloud_motion",
    "cloud_evidence",
    "cold_cloud_evidence",
    "reflective_thermal_pair",
    "WorkMasks",
    "MaskWindow",
    "build_work_masks",
    "read_mask_window",
    "mask_valid",
    "valid_at",
]

#: the classes a QA band is decoded into (``fill`` is always masked)
QA_CLASSES = ("fill", "cloud", "cloud_shadow", "cirrus", "snow", "water")

#: QA layouts understood by :func:`decode_qa`, with the document each layout follows
QA_TYPES = {
    "landsat-bqa": "Landsat-8 Level-1 BQA, pre-collection or Collection 1: told apart by the MTL file "
                   "next to it (COLLECTION_NUMBER) or, without one, by the bits in use (pre-collection "
                   "always sets the cloud/cirrus confidence bits 12-15; Collection 1 never uses bits 13-15)",
    "landsat-bqa-pre": "Landsat-8 pre-collection BQA (USGS 'Landsat 8 Quality Assessment Band', 2013-2017; "
                       "Landsat QA Tools user guide v1.4, 2017): bit 0 designated fill, 1 dropped frame, "
                       "2 terrain occlusion, 4-5 water, 6-7 reserved (cloud shadow, never populated), 8-9 "
                       "vegetation, 10-11 snow/ice, 12-13 cirrus, 14-15 cloud; two-bit fields 00 not "
                       "determined, 01 no (0-33 %), 10 maybe (34-66 %), 11 yes (67-100 %)",
    "landsat-bqa-c1": "Landsat-8 Collection 1 BQA (USGS Landsat Collection 1 Level-1 QA band): bit 0 "
                      "designated fill, 1 terrain occlusion, 2-3 radiometric saturation, 4 cloud, 5-6 cloud "
                      "confidence, 7-8 cloud shadow confidence, 9-10 snow/ice confidence, 11-12 cirrus "
                      "confidence; two-bit fields 00 not determined, 01 low, 10 medium, 11 high",
    "landsat-qa-pixel": "Landsat 8/9 Collection 2 QA_PIXEL (LSDS-1619 Collection 2 product guide): bit 0 "
                        "fill, 1 dilated cloud, 2 cirrus, 3 cloud, 4 cloud shadow, 5 snow, 6 clear, 7 water, "
                        "8-9 cloud confidence, 10-11 cloud shadow confidence, 12-13 snow/ice confidence, "
                        "14-15 cirrus confidence",
    "s2-scl": "Sentinel-2 L2A scene classification (Sen2Cor): 0 no data, 1 saturated or defective, 2 dark "
              "area / topographic shadow, 3 cloud shadow, 4 vegetation, 5 not vegetated, 6 water, "
              "7 unclassified, 8 cloud medium probability, 9 cloud high probability, 10 thin cirrus, 11 snow",
    "s2-qa60": "Sentinel-2 QA60 bit mask: bit 10 opaque clouds, bit 11 cirrus",
}

_CONFIDENCES = ("medium", "high")
_SCREEN_SIDES = ("auto", "none", "moving", "reference", "both")
#: the modalities the screen runs on by default (``cloud_screen="auto"``): reflective bands, whose
#: clouds and haze are bright (thermal and infrared ones show clouds cold or dark: not screened)
_AUTO_SCREEN_MODALITIES = modalities_with("reflective")
#: the default screen runs when at least this share of the overlap is bright in both bands
#: (:func:`cloud_pair_fraction`): the cloudy Landsat-8 red/NIR, red/SWIR1 and red/pan pairs 13-18 %,
#: the clear Sentinel-2 red/NIR chip 3.5 % (there the screen's scattered mask left the classical
#: matcher few windows: docs/trust.md)
AUTO_CLOUD_FRACTION = 0.10
#: ... and its bright areas move against the ground by at least this (work px; :func:`cloud_motion`).
#: Measured on the benchmark's cases, unperturbed and with its shift, affine and poly2 warps: the
#: cloudy Landsat-8 red/SWIR1 pair 0.42-0.53 px, red/pan 0.95-1.06 px, red/NIR 0.03-0.06 px (its
#: clouds move less than the matching noise); the clear Sentinel-2 B05/B8A subset 0.06-0.17 px, the
#: same Sentinel-2 band twice 0.00-0.01 px
AUTO_CLOUD_MOTION_PX = 0.3
#: the lattice of :func:`cloud_motion`: window side, step and search radius (decimated px), the
#: lowest correlation peak of a window that counts, and the windows each group needs
_EVIDENCE_WIN, _EVIDENCE_STEP, _EVIDENCE_SEARCH = 32, 24, 6
_EVIDENCE_MIN_PEAK = 0.5
_EVIDENCE_MIN_WINDOWS = 8
#: the motion must also exceed this in decimated pixels (the noise of its measurement)
_EVIDENCE_MIN_DECIMATED_PX = 0.2
_SCREEN_MODALITIES = modalities_with("bright_clouds")
#: modalities whose clouds are cold (thermal): against a reflective band the default screen runs
#: (bright clouds on the reflective side, cold ones on the thermal side) when at least
#: AUTO_CLOUD_FRACTION of the overlap is bright in the one band and cold in the other (:func:`cold_cloud_evidence`; the cloudy Landsat-8 red/B10 pair 12.1 %, the
#: red/NIR and red/SWIR1 pairs of the same scene 0.0 %)
_COLD_CLOUD_MODALITIES = modalities_with("cold_clouds")


@dataclass(frozen=True)
class MaskConfig:
    """Masks of either side (see the module docstring for the sources and their meaning).

    moving_mask / reference_mask: path of a mask raster (0 = masked, nonzero = valid) or None.
    moving_qa / reference_qa: path of a QA band or None; ``*_qa_type``: a key of :data:`QA_TYPES`
        (None: guessed from the file name: ``BQA``, ``QA_PIXEL``, ``SCL``, ``QA60``).
    qa_classes: QA classes masked (``fill`` always is); default clouds, shadows, cirrus, snow.
    qa_confidence: for two-bit confidences, mask from ``medium`` (Landsat "maybe"/medium and up, S2
        SCL classes 8 and 9) or only ``high``.
    cloud_screen: the built-in screen: ``auto`` (default) on a pair of reflective bands (both
        sides optical, NIR or SWIR; a pan band is optical) that shows clouds (:func:`cloud_evidence`:
        bright in both bands on at least :data:`AUTO_CLOUD_FRACTION` of the overlap, and moving
        against the ground by at least :data:`AUTO_CLOUD_MOTION_PX`), or on both sides of a
        reflective/thermal pair that shows clouds (:func:`cold_cloud_evidence`; bright clouds on the
        one, cold ones on the other), when neither side has a QA band or a mask file; ``none``; or on the ``moving``, ``reference`` or ``both`` sides whatever
        their QA bands (optical, NIR, SWIR, infrared and night modalities); True = both, False = none.
    cloud_screen_k / water_screen_k: thresholds of the screen in robust sigmas.
    mask_buffer_px: masked areas grow by this many work pixels.
    """

    moving_mask: str | None = None
    reference_mask: str | None = None
    moving_qa: str | None = None
    moving_qa_type: str | None = None
    reference_qa: str | None = None
    reference_qa_type: str | None = None
    qa_classes: tuple = ("cloud", "cloud_shadow", "cirrus", "snow")
    qa_confidence: str = "medium"
    cloud_screen: str = "auto"
    cloud_screen_k: float = 1.0
    water_screen_k: float = 2.0
    mask_buffer_px: int = 2

    def __post_init__(self):
        for name in ("moving_mask", "reference_mask", "moving_qa", "reference_qa"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, os.fspath(v))
        for name in ("moving_qa_type", "reference_qa_type"):
            v = getattr(self, name)
            if v is not None and v not in QA_TYPES:
                raise ConfigError(f"{name} must be one of {', '.join(QA_TYPES)}, got {v!r}")
        classes = (self.qa_classes,) if isinstance(self.qa_classes, str) else tuple(self.qa_classes)
        for c in classes:
            if c not in QA_CLASSES:
                raise ConfigError(f"qa_classes must name classes among {', '.join(QA_CLASSES)}, got {c!r}")
        object.__setattr__(self, "qa_classes", classes)
        if self.qa_confidence not in _CONFIDENCES:
            raise ConfigError(f"qa_confidence must be 'medium' or 'high', got {self.qa_confidence!r}")
        cs = self.cloud_screen
        if cs is True:
            cs = "both"
        elif cs is False or cs is None:
            cs = "none"
        if cs not in _SCREEN_SIDES:
            raise ConfigError(f"cloud_screen must be one of {', '.join(_SCREEN_SIDES)} (or a boolean), got {cs!r}")
        object.__setattr__(self, "cloud_screen", cs)
        for name in ("cloud_screen_k", "water_screen_k"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        b = self.mask_buffer_px
        if not isinstance(b, (int, np.integer)) or isinstance(b, bool) or b < 0:
            raise ConfigError(f"mask_buffer_px must be an integer ≥ 0, got {b!r}")

    def side(self, role: str) -> dict:
        """The sources of one side: ``{"mask", "qa", "qa_type", "screen"}``."""
        if self.cloud_screen == "auto":
            # not when the user masks either side (mask files, QA bands): then the masks are theirs
            given = any(getattr(self, f"{r}_{k}") for r in ("moving", "reference") for k in ("qa", "mask"))
            screen = "auto" if not given else False
        else:
            screen = self.cloud_screen in ("both", role)
        return {"mask": getattr(self, f"{role}_mask"), "qa": getattr(self, f"{role}_qa"),
                "qa_type": getattr(self, f"{role}_qa_type"), "screen": screen}

    def any(self) -> bool:
        return any(self.side(r)["mask"] or self.side(r)["qa"] or self.side(r)["screen"]
                   for r in ("moving", "reference"))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["qa_classes"] = list(self.qa_classes)
        return d


# --------------------------------------------------------------------------------------------------
# QA decoding
# --------------------------------------------------------------------------------------------------


def _bits(a: np.ndarray, first: int, n: int = 1) -> np.ndarray:
    return (a >> first) & ((1 << n) - 1)


def guess_qa_type(path) -> str:
    """The QA type from a file name (``..._BQA.TIF`` -> ``landsat-bqa``, ``QA_PIXEL``, ``SCL``, ``QA60``)."""
    name = Path(os.fspath(path)).name.upper()
    if "QA_PIXEL" in name:
        return "landsat-qa-pixel"
    if "BQA" in name:
        return "landsat-bqa"
    if re.search(r"(^|[_.\-])SCL([_.\-]|$)", name):
        return "s2-scl"
    if "QA60" in name:
        return "s2-qa60"
    raise ConfigError(
        f"cannot tell the QA layout of {Path(os.fspath(path)).name} from its name; give the type "
        f"(--moving-qa-type / --reference-qa-type: {', '.join(QA_TYPES)})"
    )


def landsat_bqa_collection(path=None, values: np.ndarray | None = None) -> tuple[str, str]:
    """``("pre" | "c1" | "c2", how)``: which Landsat-8 BQA layout a file uses.

    First the MTL metadata next to the file (``*MTL.txt`` in the same folder): ``COLLECTION_NUMBER =
    01``/``02`` means Collection 1/2, a ``LANDSAT_SCENE_ID`` without it (``...LGN00``) pre-collection.
    Without MTL, the values: the pre-collection layout always fills the cirrus/cloud confidence bits
    (12-15) of non-fill pixels, Collection 1 never uses bits 13-15.
    """
    if path is not None:
        folder = Path(os.fspath(path)).parent
        for mtl in sorted(folder.glob("*MTL.txt")) + sorted(folder.glob("*MTL.TXT")):
            try:
                text = mtl.read_text(errors="replace")
            except OSError:
                continue
            m = re.search(r"COLLECTION_NUMBER\s*=\s*\"?0*(\d+)", text)
            if m:
                return ("c1" if m.group(1) == "1" else "c2"), f"{mtl.name}: COLLECTION_NUMBER = {m.group(1)}"
            if re.search(r"LANDSAT_SCENE_ID\s*=", text):
                return "pre", f"{mtl.name}: LANDSAT_SCENE_ID without COLLECTION_NUMBER (pre-collection)"
    if values is not None:
        v = np.asarray(values).astype(np.int64)
        v = v[(v & 1) == 0]
        if v.size and ((v >> 13) > 0).any():
            return "pre", "bits 13-15 in use (pre-collection cloud/cirrus confidence)"
        return "c1", "bits 13-15 unused (Collection 1 layout)"
    return "c1", "no MTL file and no values; assumed Collection 1"


def decode_qa(values: np.ndarray, qa_type: str, confidence: str = "medium", source=None) -> dict:
    """Decode QA ``values`` (integer array) into boolean arrays, one per class of :data:`QA_CLASSES`.

    qa_type: a key of :data:`QA_TYPES`; ``landsat-bqa`` picks pre-collection or Collection 1 with
    :func:`landsat_bqa_collection` (``source`` = the QA file path, for its MTL).
    confidence: ``medium`` masks two-bit confidences ≥ 2 (maybe/medium), ``high`` only 3 (yes/high).
    Returns ``{class: bool array}`` with the shape of ``values`` plus ``"layout"`` (the layout used).
    """
    if qa_type not in QA_TYPES:
        raise ConfigError(f"unknown QA type {qa_type!r}; use one of {', '.join(QA_TYPES)}")
    if confidence not in _CONFIDENCES:
        raise ConfigError(f"confidence must be 'medium' or 'high', got {confidence!r}")
    a = np.asarray(values).astype(np.int64)
    level = 2 if confidence == "medium" else 3
    layout = qa_type
    if qa_type == "landsat-bqa":
        coll, how = landsat_bqa_collection(source, a)
        layout = {"pre": "landsat-bqa-pre", "c1": "landsat-bqa-c1", "c2": "landsat-qa-pixel"}[coll]
        log.info("QA band %s: %s layout (%s)", source or "", layout, how)
    out = {}
    if layout == "landsat-bqa-pre":
        out["fill"] = (_bits(a, 0) | _bits(a, 1) | _bits(a, 2)) > 0
        out["water"] = _bits(a, 4, 2) >= level
        out["cloud_shadow"] = _bits(a, 6, 2) >= level
        out["snow"] = _bits(a, 10, 2) >= level
        out["cirrus"] = _bits(a, 12, 2) >= level
        out["cloud"] = _bits(a, 14, 2) >= level
    elif layout == "landsat-bqa-c1":
        out["fill"] = (_bits(a, 0) | _bits(a, 1)) > 0
        out["cloud"] = (_bits(a, 4) > 0) | (_bits(a, 5, 2) >= level)
        out["cloud_shadow"] = _bits(a, 7, 2) >= level
        out["snow"] = _bits(a, 9, 2) >= level
        out["cirrus"] = _bits(a, 11, 2) >= level
        out["water"] = np.zeros(a.shape, bool)  # not in the C1 BQA
    elif layout == "landsat-qa-pixel":
        out["fill"] = _bits(a, 0) > 0
        out["cloud"] = (_bits(a, 1) > 0) | (_bits(a, 3) > 0) | (_bits(a, 8, 2) >= level)
        out["cloud_shadow"] = (_bits(a, 4) > 0) | (_bits(a, 10, 2) >= level)
        out["snow"] = (_bits(a, 5) > 0) | (_bits(a, 12, 2) >= level)
        out["cirrus"] = (_bits(a, 2) > 0) | (_bits(a, 14, 2) >= level)
        out["water"] = _bits(a, 7) > 0
    elif layout == "s2-scl":
        out["fill"] = (a == 0) | (a == 1)
        out["cloud"] = (a == 9) | ((a == 8) if level == 2 else np.zeros(a.shape, bool))
        out["cloud_shadow"] = (a == 3) | (a == 2)
        out["cirrus"] = a == 10
        out["snow"] = a == 11
        out["water"] = a == 6
    else:  # s2-qa60
        out["fill"] = np.zeros(a.shape, bool)
        out["cloud"] = _bits(a, 10) > 0
        out["cirrus"] = _bits(a, 11) > 0
        out["cloud_shadow"] = np.zeros(a.shape, bool)
        out["snow"] = np.zeros(a.shape, bool)
        out["water"] = np.zeros(a.shape, bool)
    out["layout"] = layout
    return out


# --------------------------------------------------------------------------------------------------
# built-in screen
# --------------------------------------------------------------------------------------------------


def screen_stats(values: np.ndarray) -> dict:
    """Scene statistics for :func:`cloud_screen` from a (decimated) sample of valid values."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if not v.size:
        return {"median": 0.0, "sigma": 0.0, "n": 0}
    med = float(np.median(v))
    sigma = float(1.4826 * np.median(np.abs(v - med)))
    return {"median": med, "sigma": sigma, "n": int(v.size)}


def cloud_screen(image: np.ndarray, valid: np.ndarray, stats: dict, modality: str = "optical",
                 cloud_k: float = 1.0, water_k: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """``(cloud, water)`` boolean (H, W) arrays of the built-in screen (module docstring).

    image: (H, W) or (H, W, C) values of the band being matched (composites are averaged); valid:
    (H, W) bool; stats: :func:`screen_stats` of the whole overlap (so every block uses the same
    thresholds); modality: water is only screened on ``nir``/``swir``; on a band whose clouds are
    cold (thermal) clouds are the pixels colder than the median − ``cloud_k`` robust sigmas.
    """
    import cv2

    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    ok = np.asarray(valid, bool) & np.isfinite(img)
    cloud = np.zeros(img.shape, bool)
    water = np.zeros(img.shape, bool)
    if stats.get("n", 0) == 0 or stats["sigma"] <= 0 or not ok.any():
        return cloud, water
    fill = np.where(ok, img, np.float32(stats["median"]))
    sm = cv2.GaussianBlur(fill, (0, 0), 1.5)
    if modality in _COLD_CLOUD_MODALITIES:
        return ok & (sm < stats["median"] - cloud_k * stats["sigma"]), water
    cloud = ok & (sm > stats["median"] + cloud_k * stats["sigma"])
    if modality in ("nir", "swir"):
        mean = cv2.blur(fill, (7, 7))
        sq = cv2.blur(fill * fill, (7, 7))
        local_std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
        water = ok & (sm < stats["median"] - water_k * stats["sigma"]) & (local_std < 0.5 * stats["sigma"])
    return cloud, water


# --------------------------------------------------------------------------------------------------
# work-grid masks
# --------------------------------------------------------------------------------------------------


@dataclass
class WorkMasks:
    """Mask rasters on the work grid: ``paths[role]`` = uint8 GeoTIFF (1 valid, 0 masked) or None;
    ``report`` = per side, what was masked (fractions of the overlap) and from which sources."""

    paths: dict = field(default_factory=lambda: {"moving": None, "reference": None})
    report: dict = field(default_factory=dict)

    def path(self, role: str):
        return self.paths.get(role)

    def any(self) -> bool:
        return any(self.paths.values())


def _open_on_grid(path, grid, what: str):
    """(dataset, WarpedVRT on ``grid`` with nearest neighbour) of a mask or QA raster."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.errors import RasterioIOError
    from rasterio.vrt import WarpedVRT

    p = Path(os.fspath(path))
    if not p.exists():
        raise InputError(f"{what} not found: {p}; check the path")
    try:
        src = rasterio.open(p)
    except RasterioIOError as exc:
        raise InputError(f"{what} {p} is not a raster GDAL can read; give a GeoTIFF or another GDAL raster") from exc
    if src.crs is None or src.transform.is_identity:
        src.close()
        raise InputError(f"{what} {p} has no CRS or geotransform; georeference it like the image it masks")
    kw = dict(crs=CRS.from_wkt(grid.crs_wkt), transform=grid.affine, width=grid.width, height=grid.height)
    from rasterio.enums import Resampling

    kw["resampling"] = Resampling.nearest
    if src.nodata is not None:
        kw.update(src_nodata=src.nodata, nodata=src.nodata)
    else:
        kw.update(add_alpha=True)
    return src, WarpedVRT(src, **kw)


def _read_vrt(vrt, window):
    data = vrt.read(1, window=window)
    inside = vrt.read_masks(1, window=window) > 0
    return data, inside


def _windows(width: int, height: int, block: int):
    from rasterio.windows import Window

    for r in range(0, height, block):
        for c in range(0, width, block):
            yield Window(c, r, min(block, width - c), min(block, height - r))


def _halo(win, halo: int, width: int, height: int):
    from rasterio.windows import Window

    c0, r0 = max(0, int(win.col_off) - halo), max(0, int(win.row_off) - halo)
    c1 = min(width, int(win.col_off + win.width) + halo)
    r1 = min(height, int(win.row_off + win.height) + halo)
    return Window(c0, r0, c1 - c0, r1 - r0), (int(win.row_off) - r0, int(win.col_off) - c0)


def _decimated_shape(grid) -> tuple[int, int, float]:
    """(height, width, factor) of the ≤ 1024-px decimated read of the work grid."""
    f = max(1.0, max(grid.width, grid.height) / 1024.0)
    return max(1, int(grid.height / f)), max(1, int(grid.width / f)), f


def _decimated_read(vrt, bands, grid) -> tuple[np.ndarray, np.ndarray]:
    """(mean of ``bands``, where it is valid): the whole work grid decimated to ≤ 1024 px a side."""
    h, w, _ = _decimated_shape(grid)
    data = vrt.read(list(bands), out_shape=(len(bands), h, w))
    masks = vrt.read_masks(list(bands), out_shape=(len(bands), h, w))
    val = data.astype(np.float64).mean(axis=0)
    return val, np.all(masks > 0, axis=0) & np.isfinite(val)


def _screen_sample(vrt, bands, grid) -> np.ndarray:
    """Valid values of ``bands`` over the whole work grid, decimated to ≤ 1024 px a side."""
    val, ok = _decimated_read(vrt, bands, grid)
    return val[ok]


def _pair_sample(sides: Mapping[str, tuple], grid) -> tuple[list, np.ndarray, float]:
    """([band of each side], both-valid (h, w) bool, decimation factor): the bands of the pair read
    onto the work grid decimated to ≤ 1024 px a side (composites averaged)."""
    import rasterio

    from .raster import warped_vrt

    h, w, f = _decimated_shape(grid)
    data, valid = [], np.ones((h, w), bool)
    for path, bands, _ in sides.values():
        with rasterio.open(path) as src, warped_vrt(src, grid, "bilinear") as vrt:
            d, ok = _decimated_read(vrt, bands, grid)
        valid &= ok
        data.append(d)
    return data, valid, f


def _bright_in_both(data: list, valid: np.ndarray, cloud_k: float) -> np.ndarray:
    """Pixels brighter than median + ``cloud_k`` robust σ (the screen's cloud rule) in every band."""
    out = valid.copy()
    for d in data:
        st = screen_stats(d[valid])
        out &= d > st["median"] + cloud_k * st["sigma"]
    return out


def cloud_pair_fraction(sides: Mapping[str, tuple], grid, cloud_k: float = 1.0) -> float | None:
    """Share of the overlap that is bright (the screen's cloud rule, median + ``cloud_k`` robust σ of
    each band) in **both** bands of the pair, on a ≤ 1024-px decimated read; None without two sides.
    Clouds are bright in every reflective band; a clear scene's bright areas differ between bands
    (vegetation is bright in NIR and dark in red)."""
    if len(sides) != 2:
        return None
    data, valid, _ = _pair_sample(sides, grid)
    return float(_bright_in_both(data, valid, cloud_k).sum() / max(int(valid.sum()), 1))


def _gradient(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Gradient magnitude (:func:`geo.similarity.gradients`), invalid pixels filled with the median."""
    from .similarity import gradients

    fill = np.where(valid, x, np.median(x[valid]) if valid.any() else 0.0).astype(np.float32)
    return np.hypot(*gradients(fill))


def _peak(c: np.ndarray) -> tuple[float, float, float]:
    """(x, y, value) of the maximum of a correlation surface, refined by a parabola on each axis."""
    iy, ix = np.unravel_index(int(np.argmax(c)), c.shape)

    def par(lo, mid, hi):
        d = lo - 2.0 * mid + hi
        return 0.0 if d >= 0 else float(np.clip(0.5 * (lo - hi) / d, -0.5, 0.5))

    dx = par(c[iy, ix - 1], c[iy, ix], c[iy, ix + 1]) if 0 < ix < c.shape[1] - 1 else 0.0
    dy = par(c[iy - 1, ix], c[iy, ix], c[iy + 1, ix]) if 0 < iy < c.shape[0] - 1 else 0.0
    return ix + dx, iy + dy, float(c[iy, ix])


def _window_motions(ga: np.ndarray, gb: np.ndarray, valid: np.ndarray, offset) -> np.ndarray:
    """(N, 5) ``x, y, dx, dy, peak``: where each lattice window of gradient image ``ga`` lies in
    ``gb`` (normalised cross-correlation, ±:data:`_EVIDENCE_SEARCH` px around the integer ``offset``)."""
    import cv2

    win, step, s = _EVIDENCE_WIN, _EVIDENCE_STEP, _EVIDENCE_SEARCH
    ox, oy = int(offset[0]), int(offset[1])
    h, w = ga.shape
    rows = []
    for y in range(max(s, s - oy), h - win - s - max(oy, 0), step):
        for x in range(max(s, s - ox), w - win - s - max(ox, 0), step):
            t = ga[y:y + win, x:x + win]
            ys, xs = y + oy - s, x + ox - s
            if t.std() <= 0 or not valid[y:y + win, x:x + win].all() \
                    or not valid[ys:ys + win + 2 * s, xs:xs + win + 2 * s].all():
                continue
            px, py, v = _peak(cv2.matchTemplate(gb[ys:ys + win + 2 * s, xs:xs + win + 2 * s], t, cv2.TM_CCOEFF_NORMED))
            rows.append((x + win / 2, y + win / 2, px - s + ox, py - s + oy, v))
    return np.asarray(rows, np.float64).reshape(-1, 5)


def _poly2_design(xy: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    u = (xy - centre) / scale
    return np.column_stack([np.ones(len(u)), u, u[:, :1] ** 2, u[:, :1] * u[:, 1:], u[:, 1:] ** 2])


def _ground_prediction(ground: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Displacement of the ground at ``at`` (M, 2): a second-order polynomial field fitted to the
    ground windows (``ground``: rows of :func:`_window_motions`; three trimmed passes), so a smooth
    misregistration of the pair (shift, affine, polynomial) is not taken for a motion."""
    xy, d = ground[:, :2], ground[:, 2:4]
    c, sc = xy.mean(0), max(float(np.abs(xy - xy.mean(0)).max()), 1.0)
    a = _poly2_design(xy, c, sc)
    keep = np.ones(len(xy), bool)
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(a[keep], d[keep], rcond=None)
        r = np.hypot(*(d - a @ coef).T)
        keep = r <= max(3.0 * 1.4826 * float(np.median(r[keep])), 0.1)
    return _poly2_design(at, c, sc) @ coef


def cloud_motion(data: list, valid: np.ndarray, bright: np.ndarray) -> dict:
    """How the bright-in-both areas move against the rest of the scene between the two bands.

    Lattice windows (:data:`_EVIDENCE_WIN` px) of the first band's gradient magnitude are located in
    the second's; windows mostly bright in both bands (more than 30 % of their pixels) are the
    candidate clouds, windows with under 5 % the ground. The ground's displacement at each cloud
    window (a second-order polynomial field fitted to the ground windows: a smooth misregistration
    of the pair) is removed, and ``motion_px`` is the length
    of the cloud windows' median remaining displacement (decimated pixels). Clouds are seen from
    another angle and a moment later by another band, so they move against the ground; bright ground
    (fields, sand, the same content twice) moves with it. ``motion_px`` is None with fewer than
    :data:`_EVIDENCE_MIN_WINDOWS` well-matched windows in either group."""
    import cv2

    ga, gb = _gradient(data[0], valid), _gradient(data[1], valid)
    han = cv2.createHanningWindow(ga.shape[::-1], cv2.CV_32F)
    (sx, sy), _ = cv2.phaseCorrelate(ga.astype(np.float32), gb.astype(np.float32), han)
    share = cv2.blur(bright.astype(np.float32), (_EVIDENCE_WIN, _EVIDENCE_WIN))
    out = {"n_cloud_windows": 0, "n_ground_windows": 0, "motion_px": None}
    offset, field = (round(sx), round(sy)), None
    for _ in range(2):  # the second pass measures against the ground's field resampled away
        gbw = gb if field is None else cv2.remap(gb, *field, cv2.INTER_CUBIC)
        rows = _window_motions(ga, gbw, valid, offset)
        rows = rows[rows[:, 4] >= _EVIDENCE_MIN_PEAK]
        at = share[rows[:, 1].astype(int), rows[:, 0].astype(int)] if len(rows) else np.zeros(0)
        cloud, ground = rows[at > 0.3], rows[at < 0.05]
        out.update(n_cloud_windows=int(len(cloud)), n_ground_windows=int(len(ground)))
        if min(len(cloud), len(ground)) < _EVIDENCE_MIN_WINDOWS:
            return {**out, "motion_px": None}
        if field is not None:
            break
        h, w = ga.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        d = _ground_prediction(ground, np.column_stack([gx.ravel(), gy.ravel()])).reshape(h, w, 2)
        field = ((gx + d[..., 0]).astype(np.float32), (gy + d[..., 1]).astype(np.float32))
        offset = (0, 0)
    rest = cloud[:, 2:4] - _ground_prediction(ground, cloud[:, :2])
    med = np.median(rest, axis=0)
    out.update(motion_px=float(np.hypot(*med)), motion_xy=[float(v) for v in med])
    return out


def cloud_evidence(sides: Mapping[str, tuple], grid, cloud_k: float = 1.0) -> dict:
    """Whether a pair of reflective bands shows clouds, for ``cloud_screen="auto"``.

    Clouds are evidenced when both hold: at least :data:`AUTO_CLOUD_FRACTION` of the overlap is
    bright in both bands (:func:`cloud_pair_fraction`), and those bright areas move against the
    ground by at least :data:`AUTO_CLOUD_MOTION_PX` work pixels (:func:`cloud_motion`, on the
    ≤ 1024-px decimated read, where it must also exceed :data:`_EVIDENCE_MIN_DECIMATED_PX`).
    Returns ``{"fraction", "motion_px" (work px), "n_cloud_windows", "n_ground_windows", "clouds":
    bool, "reason": str}``."""
    data, valid, f = _pair_sample(sides, grid)
    bright = _bright_in_both(data, valid, cloud_k)
    frac = float(bright.sum() / max(int(valid.sum()), 1))
    out = {"fraction": round(frac, 4), "motion_px": None, "n_cloud_windows": 0, "n_ground_windows": 0}
    if frac < AUTO_CLOUD_FRACTION:
        return {**out, "clouds": False, "reason": f"bright in both bands on {100 * frac:.1f} % of the overlap "
                                                  f"(below {100 * AUTO_CLOUD_FRACTION:.0f} %)"}
    mo = cloud_motion(data, valid, bright)
    motion = None if mo["motion_px"] is None else round(mo["motion_px"] * f, 3)
    out.update(mo, motion_px=motion)
    if "motion_xy" in mo:
        out["motion_xy"] = [round(v * f, 3) for v in mo["motion_xy"]]
    head = f"bright in both bands on {100 * frac:.1f} % of the overlap"
    if motion is None:
        return {**out, "clouds": False, "reason": f"{head}, too few matched windows to tell clouds from bright ground"}
    clouds = motion >= AUTO_CLOUD_MOTION_PX and mo["motion_px"] >= _EVIDENCE_MIN_DECIMATED_PX
    return {**out, "clouds": bool(clouds),
            "reason": f"{head}, moving {motion:.2f} px against the ground "
                      f"({'at least' if clouds else 'below'} {AUTO_CLOUD_MOTION_PX:g} px"
                      f"{'' if f <= 1 else f' and {_EVIDENCE_MIN_DECIMATED_PX:g} decimated px'}: "
                      f"{'clouds' if clouds else 'bright ground'})"}


def reflective_thermal_pair(modalities) -> bool:
    """Whether a pair's modalities are a reflective band and one whose clouds are cold (thermal)."""
    return any(m in _COLD_CLOUD_MODALITIES for m in modalities) and any(m in _AUTO_SCREEN_MODALITIES for m in modalities)


def cold_cloud_evidence(sides: Mapping[str, tuple], grid, cloud_k: float = 1.0) -> dict:
    """Whether a reflective band and a thermal one (in either order) show clouds, for
    ``cloud_screen="auto"``: at least :data:`AUTO_CLOUD_FRACTION` of the overlap (≤ 1024-px decimated
    read) brighter than the reflective band's median + ``cloud_k`` robust σ **and** colder than the
    thermal band's median − ``cloud_k`` robust σ. Clouds are white and cold; bright ground in
    daylight (sand, roofs, bare soil) is warm. Returns ``{"fraction", "clouds", "reason"}``."""
    data, valid, _ = _pair_sample(sides, grid)
    cold = [m in _COLD_CLOUD_MODALITIES for _, _, m in sides.values()]
    out = valid.copy()
    for d, is_cold in zip(data, cold):
        st = screen_stats(d[valid])
        out &= (d < st["median"] - cloud_k * st["sigma"]) if is_cold else (d > st["median"] + cloud_k * st["sigma"])
    frac = float(out.sum() / max(int(valid.sum()), 1))
    clouds = frac >= AUTO_CLOUD_FRACTION
    return {"fraction": round(frac, 4), "clouds": bool(clouds), "cold_side": True,
            "reason": f"bright in the reflective band and cold in the thermal one on {100 * frac:.1f} % of the "
                      f"overlap ({'at least' if clouds else 'below'} {100 * AUTO_CLOUD_FRACTION:.0f} %"
                      f"{': clouds' if clouds else ''})"}


def _auto_screen(config: MaskConfig, grid, sides: Mapping[str, tuple]) -> dict | None:
    """The decision of the default screen (``cloud_screen="auto"``), or None when it is not asked."""
    if config.cloud_screen != "auto" or not any(config.side(r)["screen"] == "auto" for r in sides):
        return None  # not asked, or the user masks a side (mask file, QA band): the masks are theirs
    if len(sides) != 2:
        return {"clouds": False, "reason": "the default screen needs both sides of the pair"}
    mods = [m for _, _, m in sides.values()]
    if reflective_thermal_pair(mods):
        return cold_cloud_evidence(sides, grid, config.cloud_screen_k)
    if not all(m in _AUTO_SCREEN_MODALITIES for m in mods):
        return {"clouds": False, "reason": "the default screen is for pairs of reflective bands, or a "
                                           "reflective band and a thermal one"}
    return cloud_evidence(sides, grid, config.cloud_screen_k)


def _open_sources(config: MaskConfig, role: str, s: dict, grid, image: tuple, auto: dict | None,
                  opened: list, rep: dict) -> dict:
    """Open the mask sources of one side on ``grid`` (appended to ``opened``; described in ``rep``):
    ``{"mask": vrt|None, "qa": vrt|None, "qa_type", "image": vrt|None, "stats", "modality", "bands"}``."""
    import rasterio

    from .raster import warped_vrt

    img_path, bands, modality = image
    out = {"mask": None, "qa": None, "qa_type": None, "image": None, "stats": None, "modality": modality,
           "bands": bands}
    if s["mask"]:
        src, out["mask"] = _open_on_grid(s["mask"], grid, f"{role} mask file")
        opened += [out["mask"], src]
        rep["sources"].append({"kind": "mask file", "path": str(s["mask"]), "meaning": "0 = masked, nonzero = valid"})
    if s["qa"]:
        qa_type = s["qa_type"] or guess_qa_type(s["qa"])
        src, out["qa"] = _open_on_grid(s["qa"], grid, f"{role} QA band")
        opened += [out["qa"], src]
        if qa_type == "landsat-bqa":
            sample = src.read(1, out_shape=(1, min(src.height, 512), min(src.width, 512)))
            coll, how = landsat_bqa_collection(s["qa"], sample)
            qa_type = {"pre": "landsat-bqa-pre", "c1": "landsat-bqa-c1", "c2": "landsat-qa-pixel"}[coll]
            rep["qa_layout_reason"] = how
        out["qa_type"] = qa_type
        rep["sources"].append({"kind": "QA band", "path": str(s["qa"]), "layout": qa_type,
                               "classes": ["fill", *config.qa_classes], "confidence": config.qa_confidence})
    if s["screen"] == "auto" and not auto["clouds"]:
        rep["sources"].append({"kind": "cloud screen", "default": True, "skipped": auto["reason"]})
    elif s["screen"] and modality not in _SCREEN_MODALITIES | _COLD_CLOUD_MODALITIES:
        log.info("cloud screen skipped on the %s side: modality %s is not optical", role, modality)
        rep["sources"].append({"kind": "cloud screen", "skipped": f"modality {modality} is not optical"})
    elif s["screen"]:
        src = rasterio.open(img_path)
        out["image"] = warped_vrt(src, grid, "bilinear")
        opened += [out["image"], src]
        out["stats"] = screen_stats(_screen_sample(out["image"], bands, grid))
        rep["sources"].append({"kind": "cloud screen", "modality": modality, "stats": out["stats"],
                               "cloud_k": config.cloud_screen_k, "water_k": config.water_screen_k,
                               "default": s["screen"] == "auto",
                               **({"reason": auto["reason"]} if s["screen"] == "auto" else {})})
    return out


def _masked_block(config: MaskConfig, v: dict, big, kernel) -> tuple[np.ndarray, dict]:
    """(bad, {source: bool array}) of one haloed window ``big``: the sources' masks, ORed and grown."""
    from .raster import BandSelection, read_on_grid

    parts = {}
    if v["mask"] is not None:
        data, inside = _read_vrt(v["mask"], big)
        parts["mask file"] = inside & (data == 0)
    if v["qa"] is not None:
        data, inside = _read_vrt(v["qa"], big)
        flags = decode_qa(data, v["qa_type"], config.qa_confidence)
        m = flags["fill"].copy()
        for c in config.qa_classes:
            m |= flags[c]
        parts["qa"] = m & inside
    if v["image"] is not None:
        img, ok = read_on_grid(v["image"], BandSelection(tuple(v["bands"])), big)
        cl, wa = cloud_screen(img, ok, v["stats"], v["modality"], config.cloud_screen_k, config.water_screen_k)
        parts["cloud screen"] = cl | wa
    bad = np.zeros((int(big.height), int(big.width)), bool)
    for m in parts.values():
        bad |= m
    if kernel is not None and bad.any():
        import cv2

        bad = cv2.dilate(bad.astype(np.uint8), kernel) > 0
    return bad, parts


def _write_side_mask(config: MaskConfig, v: dict, grid, path: Path, block: int) -> dict:
    """Write one side's work-grid mask (1 valid, 0 masked) window by window; the masked pixel counts."""
    import rasterio

    b = int(config.mask_buffer_px)
    kernel = np.ones((2 * b + 1, 2 * b + 1), np.uint8) if b else None
    prof = dict(driver="GTiff", width=grid.width, height=grid.height, count=1, dtype="uint8",
                crs=rasterio.crs.CRS.from_wkt(grid.crs_wkt), transform=grid.affine, tiled=True,
                blockxsize=256, blockysize=256, compress="deflate")
    counts = {"mask file": 0, "qa": 0, "cloud screen": 0, "total": 0}
    with rasterio.open(path, "w", **prof) as dst:
        for win in _windows(grid.width, grid.height, block):
            big, (dr, dc) = _halo(win, b, grid.width, grid.height)
            bad, parts = _masked_block(config, v, big, kernel)
            inner = (slice(dr, dr + int(win.height)), slice(dc, dc + int(win.width)))
            for k, m in parts.items():
                counts[k] += int(m[inner].sum())
            bad = bad[inner]
            counts["total"] += int(bad.sum())
            dst.write((~bad).astype(np.uint8), 1, window=win)
    return counts


def build_work_masks(config: MaskConfig, grid, sides: Mapping[str, tuple], folder, block: int = 1024,
                     progress=None) -> WorkMasks:
    """Write the work-grid mask of every side that has a source; returns a :class:`WorkMasks`.

    sides: role (``moving``/``reference``) -> ``(raster path, bands tuple, modality)`` of the image
    (used by the built-in screen). folder: where the mask GeoTIFFs go (a temporary folder the caller
    removes). Each mask is written window by window (``block`` px, with a halo of the buffer). With
    ``cloud_screen="auto"`` the report's ``"cloud_screen"`` entry holds :func:`cloud_evidence`.
    """
    out = WorkMasks()
    auto = _auto_screen(config, grid, sides)
    if auto is not None:
        out.report["cloud_screen"] = auto
    for role, image in sides.items():
        s = config.side(role)
        if not (s["mask"] or s["qa"] or s["screen"]):
            continue
        opened: list = []
        rep = {"sources": [], "masked_fraction": 0.0, "by_source": {}}
        try:
            v = _open_sources(config, role, s, grid, image, auto, opened, rep)
            if v["mask"] is None and v["qa"] is None and v["image"] is None:
                continue
            path = Path(folder) / f"{role}_mask.tif"
            counts = _write_side_mask(config, v, grid, path, block)
            n = float(grid.width * grid.height)
            rep["masked_fraction"] = round(counts["total"] / n, 6)
            rep["by_source"] = {k: round(c / n, 6) for k, c in counts.items() if k != "total"}
            rep["buffer_px"] = int(config.mask_buffer_px)
            out.paths[role] = str(path)
            out.report[role] = rep
            log.info("%s mask: %.1f %% of the work grid masked", role, 100 * rep["masked_fraction"])
        finally:
            for o in opened:
                try:
                    o.close()
                except Exception:  # pragma: no cover
                    pass
    return out


def read_mask_window(path, window) -> np.ndarray:
    """(H, W) bool valid of ``window`` (a rasterio Window of the work grid) of a work-grid mask file;
    pixels outside the grid are valid."""
    import rasterio
    from rasterio.windows import Window

    c0, r0 = int(round(window.col_off)), int(round(window.row_off))
    w, h = int(round(window.width)), int(round(window.height))
    out = np.ones((h, w), bool)
    with rasterio.open(path) as src:  # the part inside the grid, read plainly (no boundless VRT)
        x0, y0 = max(c0, 0), max(r0, 0)
        x1, y1 = min(c0 + w, src.width), min(r0 + h, src.height)
        if x1 > x0 and y1 > y0:
            out[y0 - r0:y1 - r0, x0 - c0:x1 - c0] = src.read(1, window=Window(x0, y0, x1 - x0, y1 - y0)) > 0
    return out


@dataclass(frozen=True)
class MaskWindow:
    """One tile's window (``col``, ``row``, ``width``, ``height`` on the work grid) of a work-grid mask,
    carried inside the tile task: ``bits`` = zlib of ``np.packbits(valid)`` (row-major). ``source``:
    the mask raster in the temporary folder of the process that built it, read only for a window
    this one does not cover (the similarity check reads tiles with a margin, in that process)."""

    col: int
    row: int
    width: int
    height: int
    bits: bytes
    source: str | None = None

    @classmethod
    def from_file(cls, path, window) -> "MaskWindow":
        valid = read_mask_window(path, window)
        h, w = valid.shape
        return cls(int(window.col_off), int(window.row_off), int(w), int(h),
                   zlib.compress(np.packbits(valid, axis=None).tobytes(), 6), str(path))

    def valid(self) -> np.ndarray:
        """(height, width) bool: True = valid."""
        n = self.width * self.height
        bits = np.unpackbits(np.frombuffer(zlib.decompress(self.bits), np.uint8), count=n)
        return bits.astype(bool).reshape(self.height, self.width)

    def read(self, window) -> np.ndarray:
        """(H, W) bool valid of ``window`` (a rasterio Window of the work grid)."""
        c0, r0 = int(window.col_off), int(window.row_off)
        w, h = int(window.width), int(window.height)
        if c0 >= self.col and r0 >= self.row and c0 + w <= self.col + self.width and r0 + h <= self.row + self.height:
            return self.valid()[r0 - self.row: r0 - self.row + h, c0 - self.col: c0 - self.col + w]
        if self.source and os.path.exists(self.source):
            return read_mask_window(self.source, window)
        raise ValueError(f"the mask carried by this task covers ({self.col}, {self.row}, {self.width}×{self.height}), "
                         f"not the window ({c0}, {r0}, {w}×{h}), and its source {self.source} cannot be read here")


def mask_valid(mask, window) -> np.ndarray:
    """(H, W) bool valid of ``window`` from ``mask``: a :class:`MaskWindow` or the path of a
    work-grid mask raster."""
    if isinstance(mask, MaskWindow):
        return mask.read(window)
    return read_mask_window(mask, window)


def valid_at(path, xy: np.ndarray, block: int = 512) -> np.ndarray:
    """(N,) bool: the work-grid mask ``path`` is valid at the (nearest) pixel of each of ``xy`` (N, 2)
    work-grid pixels (x = column, y = row). Points outside the grid count as valid."""
    import rasterio
    from rasterio.windows import Window

    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.ones(len(xy), bool)
    if not len(xy):
        return out
    c = np.rint(xy[:, 0]).astype(np.int64)
    r = np.rint(xy[:, 1]).astype(np.int64)
    with rasterio.open(path) as src:
        inside = (c >= 0) & (r >= 0) & (c < src.width) & (r < src.height)
        keys = (r // block) * (1 << 32) + (c // block)
        for key in np.unique(keys[inside]):
            sel = inside & (keys == key)
            br, bc = int(key >> 32) * block, int(key & ((1 << 32) - 1)) * block
            win = Window(bc, br, min(block, src.width - bc), min(block, src.height - br))
            data = src.read(1, window=win)
            out[sel] = data[r[sel] - br, c[sel] - bc] > 0
    return out
