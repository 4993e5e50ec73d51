"""Run configuration: one frozen dataclass per component and one merge point.

``CoregConfig`` groups the sections ``input``, ``tiling``, ``matching``, ``filter``, ``fit``,
``output``, ``masks`` (:class:`ufm_coreg.geo.masks.MaskConfig`) and ``quality``
(:class:`ufm_coreg.geo.quality.QualityConfig`, the thresholds of the verdict). Every front end (CLI,
QGIS, Python) builds one with :meth:`CoregConfig.from_dict` or :meth:`CoregConfig.replace`; both accept nested sections (``{"tiling": {"tile_size": 256}}``) or flat
keys (``tile_size=256``: every field name is unique across sections). An unknown key raises
:class:`~ufm_coreg.errors.ConfigError` naming the closest valid key.

The ``filter`` section is passed to :func:`ufm_coreg.geo.filtering.filter_gcps` as its
``FilterConfig``; its fields are whatever that class defines (checked when the config is built).
"""
from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

from .errors import ConfigError
from .matching.registry import MATCHER_NAMES

__all__ = [
    "InputConfig",
    "TilingConfig",
    "MatchingConfig",
    "FitConfig",
    "OutputConfig",
    "CoregConfig",
    "MATCHERS",
    "TRANSFORMS",
    "RESAMPLINGS",
    "OUTPUT_FORMATS",
]

#: the ``matcher`` names: ``auto`` and the matcher registry's (:data:`ufm_coreg.matching.registry.MATCHER_TABLE`)
MATCHERS = MATCHER_NAMES
TRANSFORMS = ("auto", "shift", "affine", "poly2", "poly3", "tps")
#: GDAL's warp kernels as gdalwarp's -r spells them (``nearest`` = ``near``); the list
#: ``ufm_coreg.geo.warp.warp_kernels`` derives from rasterio.enums.Resampling, kept here without
#: importing rasterio (a test checks that the two agree)
RESAMPLINGS = ("nearest", "near", "bilinear", "cubic", "cubicspline", "lanczos", "average", "mode", "max", "min",
               "med", "q1", "q3", "sum", "rms")
OUTPUT_FORMATS = ("COG", "GTiff")
FALLBACKS = ("none", "shift")
COARSE_SEARCH = ("auto", "off")


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(str, choices))}, got {value!r}")


def _check_positive(name: str, value, allow_none: bool = False, integer: bool = False) -> None:
    if value is None and allow_none:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
    if integer:
        ok = ok and float(value).is_integer()
    if not ok:
        kind = "a positive integer" if integer else "a positive number"
        raise ConfigError(f"{name} must be {kind}, got {value!r}")


@dataclass(frozen=True)
class InputConfig:
    """How each raster is read.

    Bands are 1-based; ``*_rgb`` uses bands 1-3 as a composite (averaged to one band by the matcher's
    normalisation) instead of ``*_band``. A band left None is chosen from the band descriptions
    (:func:`ufm_coreg.geo.raster.select_band_pair`: "VV" of a SAR stack, the red band "B4" of a
    Sentinel-2 or Landsat 8/9 stack, otherwise band 1; the choice and its reason go to the report). Modalities are names from :mod:`ufm_coreg.modalities` or
    ``"auto"`` (guessed; the guess and its reason go to the report). ``work_resolution`` is the
    work-grid pixel size in reference CRS units (default: the coarser of the two rasters).
    ``gdal_cache_mb`` bounds GDAL's block cache so that memory does not grow with the scene.
    """

    moving_band: int | None = None
    reference_band: int | None = None
    moving_rgb: bool = False
    reference_rgb: bool = False
    moving_modality: str = "auto"
    reference_modality: str = "auto"
    work_resolution: float | None = None
    gdal_cache_mb: int = 64

    def __post_init__(self):
        _check_positive("moving_band", self.moving_band, allow_none=True, integer=True)
        _check_positive("reference_band", self.reference_band, allow_none=True, integer=True)
        _check_positive("work_resolution", self.work_resolution, allow_none=True)
        _check_positive("gdal_cache_mb", self.gdal_cache_mb, integer=True)
        from .modalities import get_modality

        for key in ("moving_modality", "reference_modality"):
            value = getattr(self, key)
            if value != "auto":
                get_modality(value)


@dataclass(frozen=True)
class TilingConfig:
    """Tiles laid over the overlap on the work grid (sizes in work pixels).

    ``min_valid``: the fraction of a tile that must be valid in both rasters for it to be matched;
    ``max_tiles``: at most this many tiles, picked spread evenly over the overlap;
    ``batch_size``: tiles handed to the executor at once (progress and cancellation between batches).
    """

    tile_size: int = 512
    tile_overlap: int = 0
    max_tiles: int = 64
    min_valid: float = 0.5
    batch_size: int = 8
    workers: int = 1

    def __post_init__(self):
        _check_positive("tile_size", self.tile_size, integer=True)
        if self.tile_size < 32:
            raise ConfigError(f"tile_size must be at least 32 work pixels, got {self.tile_size}")
        if not (isinstance(self.tile_overlap, int) and 0 <= self.tile_overlap < self.tile_size):
            raise ConfigError(
                f"tile_overlap must be an integer in [0, tile_size), got {self.tile_overlap!r}"
            )
        _check_positive("max_tiles", self.max_tiles, integer=True)
        _check_positive("batch_size", self.batch_size, integer=True)
        _check_positive("workers", self.workers, integer=True)
        if not (isinstance(self.min_valid, (int, float)) and 0.0 < self.min_valid <= 1.0):
            raise ConfigError(f"min_valid must be a fraction in (0, 1], got {self.min_valid!r}")


@dataclass(frozen=True)
class MatchingConfig:
    """Which matcher runs on every tile (``auto`` asks the matcher registry) and its options.

    ``matcher`` is a registry name or, from Python, a matcher object (picklable for process pools).
    ``matcher_options``: keyword options of the matcher, those its registry entry lists
    (:data:`ufm_coreg.matching.registry.MATCHER_TABLE`; for UFM the network's settings and
    ``preset``, a name or, from Python, a :class:`~ufm_coreg.matching.presets.MatcherPreset`),
    checked when the run starts. ``max_shift`` (work px) is passed to matchers that search a bounded
    displacement, and bounds the coarse search. ``coarse_search``: ``"auto"`` (default) estimates
    one displacement for the whole overlap on a coarse grid before the tiles are matched and reads
    the moving tiles displaced by it when it is confident and at least 16 px
    (:mod:`ufm_coreg.coarse`); ``"off"`` skips it.
    ``rotation_search`` (off by default): before the coarse search, match the moving image rotated
    in steps of ``rotation_step`` degrees on the coarse grid and, when another rotation than 0° wins,
    read every moving tile through the rotation found (:mod:`ufm_coreg.rotation`).
    """

    matcher: Any = "auto"
    weights: str | None = None
    device: str = "auto"
    max_shift: float | None = None
    matcher_options: Mapping[str, Any] = field(default_factory=dict)
    coarse_search: str = "auto"
    rotation_search: bool = False
    rotation_step: float = 90.0

    def __post_init__(self):
        if not isinstance(self.rotation_search, bool):
            raise ConfigError(f"rotation_search must be true or false, got {self.rotation_search!r}")
        if not (isinstance(self.rotation_step, (int, float)) and 1.0 <= self.rotation_step <= 180.0):
            raise ConfigError(f"rotation_step must be between 1 and 180 degrees, got {self.rotation_step!r}")
        if isinstance(self.matcher, str):
            _check_choice("matcher", self.matcher, MATCHERS)
        elif not callable(getattr(self.matcher, "match", None)):
            raise ConfigError(f"matcher must be a name ({', '.join(MATCHERS)}) or an object with a match method")
        _check_positive("max_shift", self.max_shift, allow_none=True)
        _check_choice("device", self.device, ("auto", "cpu", "cuda"))
        _check_choice("coarse_search", self.coarse_search, COARSE_SEARCH)
        if not isinstance(self.matcher_options, Mapping):
            raise ConfigError(f"matcher_options must be a mapping, got {self.matcher_options!r}")


@dataclass(frozen=True)
class FitConfig:
    """The transform: a kind or ``auto`` (cross-validated choice among ``candidates``).

    ``fallback="shift"``: when too few GCPs survive for the chosen kind, fit a shift instead of failing.
    ``reject_k``: the final pass drops GCPs whose residual exceeds ``reject_k`` robust sigmas.
    ``min_gcps``: fewer good GCPs than this is a failure (unless the shift fallback applies).
    ``max_points``: the fit uses at most this many GCPs, the best of a coarse grid so they stay spread
    evenly (model selection by cross-validation costs O(N³) for the TPS).
    """

    transform: str = "auto"
    candidates: tuple = ("shift", "affine", "poly2", "poly3", "tps")
    fallback: str = "none"
    reject_k: float = 3.0
    min_gcps: int = 3
    max_points: int = 1000

    def __post_init__(self):
        _check_choice("transform", self.transform, TRANSFORMS)
        _check_choice("fallback", self.fallback, FALLBACKS)
        cands = tuple(self.candidates)
        object.__setattr__(self, "candidates", cands)
        for c in cands:
            _check_choice("candidates", c, TRANSFORMS[1:])
        if not cands:
            raise ConfigError("candidates must name at least one transform kind")
        _check_positive("reject_k", self.reject_k)
        _check_positive("min_gcps", self.min_gcps, integer=True)
        _check_positive("max_points", self.max_points, integer=True)


@dataclass(frozen=True)
class OutputConfig:
    """What is written. ``"auto"`` side outputs go next to the output raster (and are not written
    without one): ``report`` = OUTPUT stem + ``.report.json``, ``points`` (QGIS Georeferencer) = stem +
    ``.points``, ``gcps`` (GeoPackage) = stem + ``.gcps.gpkg``; None = not written.

    The aligned raster is on the reference grid (reference CRS, pixel size, alignment and extent).
    ``no_resample`` (shift/affine only): the moving pixels unchanged with a corrected geotransform.
    ``tile_map``: GeoJSON of where matching worked, one polygon per tile; ``"auto"`` = REPORT stem +
    ``.tiles.geojson`` next to a written report when the verdict is not a plain ``aligned``; None = never.
    A report given explicitly (not ``"auto"``) is written even when the run is refused.
    """

    format: str = "COG"
    creation_options: Mapping[str, str] = field(default_factory=dict)
    resampling: str = "cubic"
    no_resample: bool = False
    report: str | None = "auto"
    points: str | None = "auto"
    gcps: str | None = "auto"
    gcp_csv: str | None = None
    vrt: str | None = None
    overwrite: bool = False
    block_size: int = 512
    tile_map: str | None = "auto"

    def __post_init__(self):
        _check_choice("format", self.format, OUTPUT_FORMATS)
        _check_choice("resampling", self.resampling, RESAMPLINGS)
        _check_positive("block_size", self.block_size, integer=True)
        if self.block_size % 16:
            raise ConfigError(f"block_size must be a multiple of 16, got {self.block_size}")
        if not isinstance(self.creation_options, Mapping):
            raise ConfigError(f"creation_options must be a mapping, got {self.creation_options!r}")
        if self.creation_options:
            from .geo.warp import check_creation_options  # GDAL judges them against the driver

            check_creation_options(self.format, self.creation_options)


def _filter_config_cls():
    from .geo.filtering import FilterConfig

    return FilterConfig


def _quality_config_cls():
    from .geo.quality import QualityConfig

    return QualityConfig


def _mask_config_cls():
    from .geo.masks import MaskConfig

    return MaskConfig


#: sections defined in their own modules, imported on use (``ufm_coreg`` stays light)
_LAZY = {"filter": _filter_config_cls, "masks": _mask_config_cls, "quality": _quality_config_cls}

_SECTIONS = {
    "input": InputConfig,
    "tiling": TilingConfig,
    "matching": MatchingConfig,
    "filter": None,  # ufm_coreg.geo.filtering.FilterConfig, imported on use
    "fit": FitConfig,
    "output": OutputConfig,
    "masks": None,  # ufm_coreg.geo.masks.MaskConfig
    "quality": None,  # ufm_coreg.geo.quality.QualityConfig
}


def _section_cls(name: str):
    cls = _SECTIONS[name]
    return _LAZY[name]() if cls is None else cls


def _field_names(cls) -> list[str]:
    return [f.name for f in fields(cls)]


def _flat_index() -> dict[str, str]:
    """Flat key -> section name (field names are unique across sections)."""
    index: dict[str, str] = {}
    for section in _SECTIONS:
        for name in _field_names(_section_cls(section)):
            index.setdefault(name, section)
    return index


def _unknown(key: str, valid: list[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(valid))}"
    return ConfigError(f"unknown configuration key {key!r} in {where}{hint}")


def _build(cls, values: Mapping[str, Any], where: str):
    valid = _field_names(cls)
    for key in values:
        if key not in valid:
            raise _unknown(key, valid, where)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid value in {where}: {exc}") from exc


@dataclass(frozen=True)
class CoregConfig:
    """Everything one co-registration run needs besides the file paths."""

    input: InputConfig = field(default_factory=InputConfig)
    tiling: TilingConfig = field(default_factory=TilingConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    filter: Any = None
    fit: FitConfig = field(default_factory=FitConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    masks: Any = None
    quality: Any = None

    def __post_init__(self):
        for name in ("filter", "masks", "quality"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, _LAZY[name]()())

    # -- the one merge point -------------------------------------------------------------------
    def replace(self, overrides: Mapping[str, Any] | None = None, **kw) -> "CoregConfig":
        """A copy with ``overrides`` applied (nested sections or flat keys; ``None`` values are
        ignored so that front ends can pass unset options straight through)."""
        merged: dict[str, Any] = dict(overrides or {})
        merged.update(kw)
        per_section: dict[str, dict] = {s: {} for s in _SECTIONS}
        index = _flat_index()
        for key, value in merged.items():
            if key in _SECTIONS:
                if value is None:
                    continue
                if dataclasses.is_dataclass(value) and isinstance(value, _section_cls(key)):
                    value = {f.name: getattr(value, f.name) for f in fields(value)}
                if not isinstance(value, Mapping):
                    raise ConfigError(f"configuration section {key!r} must be a mapping, got {value!r}")
                valid = _field_names(_section_cls(key))
                for k, v in value.items():
                    if k not in valid:
                        raise _unknown(k, valid, f"section {key!r}")
                    per_section[key][k] = v
            elif key in index:
                if value is not None:
                    per_section[index[key]][key] = value
            else:
                raise _unknown(key, list(index) + list(_SECTIONS), "the configuration")
        new = {}
        for section, values in per_section.items():
            current = getattr(self, section)
            if values:
                base = {f.name: getattr(current, f.name) for f in fields(current)}
                base.update(values)
                new[section] = _build(_section_cls(section), base, f"section {section!r}")
            else:
                new[section] = current
        return CoregConfig(**new)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None = None, **kw) -> "CoregConfig":
        """Defaults updated by ``d`` (nested or flat) and keyword overrides."""
        return cls().replace(d, **kw)

    def to_dict(self) -> dict:
        """Nested plain dict (JSON-serialisable), the inverse of :meth:`from_dict`."""
        out = {}
        for section in _SECTIONS:
            obj = getattr(self, section)
            vals = {}
            for f in fields(obj):
                v = getattr(obj, f.name)
                if isinstance(v, Mapping):
                    v = dict(v)
                elif isinstance(v, tuple):
                    v = list(v)
                vals[f.name] = v
            out[section] = vals
        return out
