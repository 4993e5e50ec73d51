"""Tiles over the overlap of the work grid: laying, a cheap validity estimate, an even cap.

A tile is a window of the work grid (sizes in work pixels). Tiles are laid on a regular grid with
``tile_size - tile_overlap`` spacing, the last row/column flush with the grid edge. Their valid
fraction is first estimated on a coarse *coverage* read (at most ``COVERAGE_MAX_PX`` pixels per side,
so the whole scene is never held at full resolution); the tiles with too little valid data are
skipped and at most ``max_tiles`` are kept, chosen by farthest-point sampling of their centres so they
spread evenly over the overlap. Workers re-check the valid fraction on the full-resolution window.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["Tile", "lay_tiles", "Coverage", "read_coverage", "select_tiles", "coarse_grid", "COVERAGE_MAX_PX"]

#: the coarse coverage read has at most this many pixels on its longer side
COVERAGE_MAX_PX = 1024


@dataclass(frozen=True)
class Tile:
    """One window of the work grid: ``col``/``row`` of its top-left pixel, ``width``/``height``."""

    id: int
    col: int
    row: int
    width: int
    height: int

    @property
    def window(self):
        from rasterio.windows import Window

        return Window(self.col, self.row, self.width, self.height)

    @property
    def centre(self) -> tuple[float, float]:
        return (self.col + (self.width - 1) / 2.0, self.row + (self.height - 1) / 2.0)

    def to_dict(self) -> dict:
        return {"col": self.col, "row": self.row, "width": self.width, "height": self.height}


def _starts(length: int, size: int, step: int) -> list[int]:
    if length <= size:
        return [0]
    n = int(math.ceil((length - size) / step)) + 1
    starts = [min(i * step, length - size) for i in range(n)]
    return sorted(set(starts))


def lay_tiles(width: int, height: int, tile_size: int, tile_overlap: int = 0) -> list[Tile]:
    """Tiles covering a ``width``×``height`` grid, row-major; tiles are clipped to the grid when it
    is smaller than ``tile_size``."""
    step = max(1, tile_size - tile_overlap)
    tw, th = min(tile_size, width), min(tile_size, height)
    tiles = []
    for r in _starts(height, th, step):
        for c in _starts(width, tw, step):
            tiles.append(Tile(len(tiles), c, r, tw, th))
    return tiles


@dataclass
class Coverage:
    """Coarse validity of both rasters on the work grid: ``valid`` (h, w) bool, ``factor`` work
    pixels per coverage pixel."""

    valid: np.ndarray
    factor: float
    moving_fraction: float
    reference_fraction: float

    def fraction(self, tile: Tile) -> float:
        """Estimated fraction of ``tile`` valid in both rasters."""
        f = self.factor
        h, w = self.valid.shape
        r0 = int(math.floor(tile.row / f))
        c0 = int(math.floor(tile.col / f))
        r1 = max(r0 + 1, int(math.ceil((tile.row + tile.height) / f)))
        c1 = max(c0 + 1, int(math.ceil((tile.col + tile.width) / f)))
        sub = self.valid[min(r0, h - 1): min(r1, h), min(c0, w - 1): min(c1, w)]
        return float(sub.mean()) if sub.size else 0.0


def coarse_grid(grid, factor: float):
    """``(grid at about 1/factor of its resolution, the exact factor)``: same origin and extent,
    ``ceil(size / factor)`` pixels a side."""
    from .grid import GridSpec

    w = max(1, int(math.ceil(grid.width / factor)))
    h = max(1, int(math.ceil(grid.height / factor)))
    a, b, c, d, e, f = grid.transform[:6]
    return GridSpec(grid.crs_wkt, (a * grid.width / w, b, c, d, e * grid.height / h, f), w, h), grid.width / w


def read_coverage(moving_path: str, moving_bands, reference_path: str, reference_bands, grid) -> Coverage:
    """Read the validity of both rasters on a coarse version of ``grid`` (nearest neighbour)."""
    import rasterio

    from .raster import read_on_grid, warped_vrt

    factor = max(1.0, max(grid.width, grid.height) / COVERAGE_MAX_PX)
    coarse, factor = coarse_grid(grid, factor)
    from rasterio.windows import Window

    win = Window(0, 0, coarse.width, coarse.height)

    try:  # the caller's GDAL options (rasterio keeps them per thread): the reading threads get them too
        options = dict(rasterio.env.getenv())
    except rasterio.errors.EnvError:  # no rasterio.Env active
        options = {}

    def validity(path, bands):
        with rasterio.Env(**options), rasterio.open(path) as src, warped_vrt(src, coarse, "nearest") as vrt:
            return read_on_grid(vrt, bands, win, src, coarse)[1]

    # both rasters at once: without overviews GDAL decodes every block of each whole scene here, and
    # it releases the GIL while it does (one dataset handle per thread)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        valids = list(pool.map(validity, (moving_path, reference_path), (moving_bands, reference_bands)))
    both = valids[0] & valids[1]
    return Coverage(both, factor, float(valids[0].mean()), float(valids[1].mean()))


def farthest_point_order(points: np.ndarray, k: int) -> np.ndarray:
    """Indexes of ``k`` of ``points`` (N, 2) picked by farthest-point sampling (deterministic: starts
    from the point nearest the top-left corner)."""
    n = len(points)
    if k >= n:
        return np.arange(n)
    start = int(np.argmin(points[:, 0] + points[:, 1]))
    chosen = [start]
    d = np.hypot(*(points - points[start]).T)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.hypot(*(points - points[i]).T))
    return np.sort(np.asarray(chosen))


def select_tiles(tiles: list[Tile], coverage: Coverage | None, min_valid: float, max_tiles: int):
    """Split ``tiles`` into the ones to match and the others.

    Returns ``(selected, statuses)``: the tiles to match and a dict tile id -> (status string,
    estimated valid fraction) for every tile (``"pending"`` for the selected ones).
    """
    statuses: dict[int, tuple[str, float]] = {}
    candidates = []
    for t in tiles:
        frac = coverage.fraction(t) if coverage is not None else 1.0
        if frac < min_valid:
            statuses[t.id] = (f"skipped: {frac:.0%} valid, below min_valid {min_valid:.0%}", frac)
        else:
            candidates.append(t)
            statuses[t.id] = ("pending", frac)
    if len(candidates) > max_tiles:
        centres = np.array([t.centre for t in candidates], float)
        keep = set(farthest_point_order(centres, max_tiles).tolist())
        selected = []
        for i, t in enumerate(candidates):
            if i in keep:
                selected.append(t)
            else:
                statuses[t.id] = (f"not selected: more than max_tiles {max_tiles} tiles", statuses[t.id][1])
    else:
        selected = candidates
    return selected, statuses
