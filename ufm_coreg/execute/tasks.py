"""The tile task every executor runs: read two windows onto the work grid, match them.

A :class:`TileTask` is small and picklable (raster paths, band choice, the work grid, the window,
the matcher spec); :func:`run_tile_task` is a module-level function so a process pool or a Dask
cluster can call it. Workers keep their matcher and open rasters between tasks (per process).

The result holds only matches (moving-tile and reference-tile pixels, x = column, y = row, 0-based
pixel centres of the tile) and a status, never pixels.
"""
from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError, UfmError

log = logging.getLogger(__name__)

__all__ = ["MatcherSpec", "TileTask", "TileResult", "run_tile_task", "build_matcher", "close_cached_readers",
           "warped_grid", "moving_to_work"]


@dataclass(frozen=True)
class MatcherSpec:
    """How a worker builds its matcher: a registry name (already resolved from ``auto``), weights,
    device and keyword options; or ``instance``, a ready matcher object (must be picklable for
    process pools)."""

    name: str
    weights: str | None = None
    device: str = "auto"
    options: tuple = ()
    instance: Any = None

    def key(self):
        return (self.name, self.weights, self.device, self.options, id(self.instance))


@dataclass(frozen=True)
class TileTask:
    """Match one tile. ``moving``/``reference``: (path, bands tuple); ``grid``: the work
    :class:`~ufm_coreg.geo.grid.GridSpec`; ``tile``: a :class:`~ufm_coreg.geo.tiling.Tile`;
    ``masks``: (moving, reference) work-grid masks, each a :class:`~ufm_coreg.geo.masks.MaskWindow`
    (the tile's window, carried with the task), the path of a work-grid mask raster (0 = masked), or
    None: masked pixels are invalid for the matcher. ``moving_offset``: (dx, dy) whole work px the
    moving tile is read displaced by (the coarse search's finding, :mod:`ufm_coreg.coarse`): its
    pixel (x, y) is the work grid's (x + dx, y + dy); the moving mask window moves with it.
    ``moving_warp``: None, or a 2×3 affine (nested tuples) of work-grid pixels: the moving tile is
    read through it, its pixel at work position p showing the moving image's work-grid pixel
    ``moving_warp(p)`` (the rotation search's finding, :mod:`ufm_coreg.rotation`; used instead of
    ``moving_offset``, and the task then carries no moving mask window). ``screened``: the masks hide
    clouds of a thermal/reflective pair, and the tile is matched by masked correlation over the
    pixels clear in both (:func:`~ufm_coreg.matching.structural.screened_correlation`) instead of
    the matcher."""

    tile: Any
    moving: tuple
    reference: tuple
    grid: Any
    modalities: tuple
    matcher: MatcherSpec
    min_valid: float = 0.5
    resampling: str = "bilinear"
    gdal_cache_mb: int = 64
    masks: tuple = (None, None)
    moving_offset: tuple = (0, 0)
    moving_warp: tuple | None = None
    screened: bool = False


@dataclass
class TileResult:
    """What a worker returns for one tile.

    status: ``"matched"``, ``"no matches"``, ``"skipped: ..."`` or ``"failed: ..."``.
    keypoints0: (N, 2) moving-tile pixels; keypoints1: (N, 2) reference-tile pixels; confidence (N,);
    sigma2 (N,) or None. valid_fraction: measured on the full-resolution window (both rasters).
    """

    tile_id: int
    status: str
    valid_fraction: float
    keypoints0: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    keypoints1: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sigma2: np.ndarray | None = None
    seconds_read: float = 0.0
    seconds_match: float = 0.0
    extras: dict = field(default_factory=dict)

    @property
    def n_matches(self) -> int:
        return int(len(self.keypoints0))

    def match_result(self):
        from ..matching.base import MatchResult

        return MatchResult(self.keypoints0, self.keypoints1, self.confidence, self.sigma2, dict(self.extras))


# --------------------------------------------------------------------------------------------------
# per-process caches (matcher, open rasters)
# --------------------------------------------------------------------------------------------------

_MATCHERS: dict = {}
_READERS: "OrderedDict[tuple, tuple]" = OrderedDict()
_MAX_READERS = 4


def build_matcher(name: str, weights: str | None = None, device: str = "auto", **options):
    """A matcher by registry name (``ufm``, ``classical``, ``sift``, ``orb``, ``akaze``), built by
    :func:`ufm_coreg.matching.registry.get_matcher`."""
    from ..matching.registry import get_matcher

    return get_matcher(name, weights=weights, device=device, **options)


def _matcher(spec: MatcherSpec):
    if spec.instance is not None:
        return spec.instance
    key = spec.key()
    m = _MATCHERS.get(key)
    if m is None:
        try:
            m = build_matcher(spec.name, spec.weights, spec.device, **dict(spec.options))
        except TypeError as exc:
            raise ConfigError(f"invalid option for the {spec.name} matcher: {exc}") from exc
        _MATCHERS.clear()  # one matcher per process at a time (models can be large)
        _MATCHERS[key] = m
    return m


def _reader(path: str, grid, resampling: str):
    import rasterio

    from ..geo.raster import warped_vrt

    key = (path, grid, resampling)
    hit = _READERS.get(key)
    if hit is not None:
        _READERS.move_to_end(key)
        return hit
    src = rasterio.open(path)
    vrt = warped_vrt(src, grid, resampling, **_rotated_scale(src, grid))
    _READERS[key] = (src, vrt)
    while len(_READERS) > _MAX_READERS:
        _, (s, v) = _READERS.popitem(last=False)
        v.close()
        s.close()
    return src, vrt


def _rotated_scale(src, grid) -> dict:
    """GDAL's warp options ``XSCALE``/``YSCALE`` for a rotated ``grid`` (a tile read through a
    rotation, :func:`warped_grid`): GDAL derives its kernel's scale per axis and, on a grid rotated
    by 90°, widens a bilinear kernel to several source pixels (measured: values off by up to 20 %
    where nearest neighbour is exact). The scale is the one of the unrotated grid: source pixel size
    over work pixel size, at most 1. Empty for a grid without rotation terms."""
    a, b, _, d, e, _ = grid.transform[:6]
    if abs(b) < 1e-12 * abs(a or 1.0) and abs(d) < 1e-12 * abs(e or 1.0):
        return {}
    from rasterio.crs import CRS
    from rasterio.warp import transform_bounds

    left, bottom, right, top = transform_bounds(src.crs, CRS.from_wkt(grid.crs_wkt), *src.bounds)
    size = min((right - left) / src.width, (top - bottom) / src.height)
    scale = min(1.0, size / grid.res)
    return {"XSCALE": f"{scale:.6g}", "YSCALE": f"{scale:.6g}"}


def close_cached_readers() -> None:
    """Close the rasters this process keeps open between tasks."""
    while _READERS:
        _, (s, v) = _READERS.popitem()
        try:
            v.close()
            s.close()
        except Exception:  # pragma: no cover - closing never matters more than the result
            pass


# --------------------------------------------------------------------------------------------------
# the task
# --------------------------------------------------------------------------------------------------


def warped_grid(grid, warp):
    """``grid`` read through ``warp`` (2×3, work pixel centres -> work pixel centres): the grid whose
    pixel p lies where ``grid``'s pixel ``warp(p)`` lies (a rotated geotransform; GDAL's warper reads
    through it like through any other)."""
    from affine import Affine

    from ..geo.grid import GridSpec

    (a, b, c), (d, e, f) = warp
    A = Affine.translation(0.5, 0.5) @ Affine(a, b, c, d, e, f) @ Affine.translation(-0.5, -0.5)
    return GridSpec(grid.crs_wkt, tuple(grid.affine @ A)[:6], grid.width, grid.height)


def moving_to_work(task: TileTask, keypoints: np.ndarray) -> np.ndarray:
    """Moving-tile pixels of ``task`` -> work-grid pixels of the moving image (its tile origin, then
    its ``moving_warp`` or ``moving_offset``)."""
    xy = np.asarray(keypoints, float) + [task.tile.col, task.tile.row]
    if task.moving_warp is not None:
        W = np.asarray(task.moving_warp, float)
        return xy @ W[:, :2].T + W[:, 2]
    return xy + np.asarray(task.moving_offset or (0, 0), float)


def read_tile_pair(task: TileTask):
    """``(moving image, moving valid, reference image, reference valid)`` of the task's window; the
    masks' pixels are invalid."""
    mov, mov_ok, mov_clear, ref, ref_ok, ref_clear = read_tile_sides(task)
    return mov, _usable(mov_ok, mov_clear), ref, _usable(ref_ok, ref_clear)


def _usable(valid: np.ndarray, clear: np.ndarray | None) -> np.ndarray:
    """A side's valid data that its mask leaves (``clear`` None: no mask)."""
    return valid if clear is None else valid & clear


def read_tile_sides(task: TileTask):
    """``(moving image, its valid data, its mask's clear pixels or None, the same three of the
    reference)`` of the task's window."""
    from rasterio.windows import Window

    from ..geo.raster import BandSelection, read_on_grid

    win = task.tile.window
    dx, dy = (int(v) for v in (task.moving_offset or (0, 0)))
    out = []
    masks = tuple(task.masks or (None, None)) + (None, None)
    for side, ((path, bands), mask) in enumerate(zip((task.moving, task.reference), masks)):
        grid, mwin = task.grid, win
        if side == 0 and task.moving_warp is not None:
            grid = warped_grid(task.grid, task.moving_warp)
        elif side == 0 and (dx or dy):
            # the moving raster on the work grid moved by (dx, dy) px: its window `win` is the work
            # grid's window moved by (dx, dy), read without leaving the grid's own extent behind
            grid = task.grid.shifted(dx, dy)
            mwin = Window(win.col_off + dx, win.row_off + dy, win.width, win.height)
        src, vrt = _reader(path, grid, task.resampling)
        img, valid = read_on_grid(vrt, BandSelection(tuple(bands)), win, src, grid)
        clear = None
        if mask:
            from ..geo.masks import mask_valid

            clear = mask_valid(mask, mwin)
        out += [img, valid, clear]
    return tuple(out)


def read_task(task: TileTask):
    """:func:`read_tile_pair` in the task's GDAL environment, plus the fraction of the window valid in
    both rasters: ``(mov, mov_valid, ref, ref_valid, valid_fraction)``."""
    from ..geo.raster import gdal_env

    with gdal_env(task.gdal_cache_mb):
        mov, mov_valid, ref, ref_valid = read_tile_pair(task)
    both = mov_valid & ref_valid
    return mov, mov_valid, ref, ref_valid, float(both.mean()) if both.size else 0.0


def read_screened(task: TileTask):
    """``(sides, valid fraction)`` of a ``screened`` task: :func:`read_tile_sides` in the task's GDAL
    environment, and the fraction of the window valid and unmasked in both rasters."""
    from ..geo.raster import gdal_env

    with gdal_env(task.gdal_cache_mb):
        sides = read_tile_sides(task)
    both = _usable(sides[1], sides[2]) & _usable(sides[4], sides[5])
    return sides, float(both.mean()) if both.size else 0.0


def match_screened(sides, modalities):
    """:func:`~ufm_coreg.matching.structural.screened_correlation` of :func:`read_tile_sides`'s
    ``sides``, around the displacement the tiles are read with (the whole overlap's,
    :func:`ufm_coreg.coarse.screened_offset`)."""
    from ..matching.structural import screened_correlation

    mov, mov_ok, mov_clear, ref, ref_ok, ref_clear = sides
    return screened_correlation(mov, ref, modalities, mov_ok, ref_ok, mov_clear, ref_clear, tile_shift=0.0)


def run_tile_task(task: TileTask) -> TileResult:
    """Read the tile of both rasters on the work grid and match moving -> reference (a ``screened``
    task by masked correlation, :func:`match_screened`).

    Errors that are the user's to fix (:class:`~ufm_coreg.errors.UfmError`) and interruptions
    propagate; any other exception marks the tile ``failed`` and is logged.
    """
    from ..matching.base import drop_invalid

    tid = task.tile.id
    t0 = time.perf_counter()
    if task.screened:
        sides, frac = read_screened(task)
    else:
        mov, mov_valid, ref, ref_valid, frac = read_task(task)
    t1 = time.perf_counter()
    if frac < task.min_valid:
        return TileResult(tid, f"skipped: {frac:.0%} valid, below min_valid {task.min_valid:.0%}", frac,
                          seconds_read=t1 - t0)
    try:
        if task.screened:
            res = match_screened(sides, task.modalities)
        else:
            res = _matcher(task.matcher).match(mov, ref, modalities=task.modalities, mask0=mov_valid, mask1=ref_valid)
            res = drop_invalid(res, mov_valid, ref_valid)
    except UfmError:
        raise
    except Exception as exc:  # a bad tile must not sink the whole scene
        log.warning("tile %d: the matcher failed: %s", tid, exc, exc_info=log.isEnabledFor(logging.DEBUG))
        return TileResult(tid, f"failed: {type(exc).__name__}: {exc}", frac, seconds_read=t1 - t0,
                          seconds_match=time.perf_counter() - t1)
    t2 = time.perf_counter()
    extras = {k: v for k, v in (res.extras or {}).items() if isinstance(v, (int, float, str, bool, list))}
    return TileResult(
        tid,
        "matched" if len(res) else "no matches",
        frac,
        res.keypoints0,
        res.keypoints1,
        res.confidence,
        res.sigma2,
        t1 - t0,
        t2 - t1,
        extras,
    )
