"""Shared pieces of the plots: Agg figures that Jupyter shows, compact PNGs, display stretch, and
decimated (windowed / overview) raster reads onto a display grid."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import InputError

log = logging.getLogger("ufm_coreg.viz")


_FIGURE_CLASS = None


def _figure_class():
    """matplotlib's Figure plus ``_repr_png_``, so Jupyter shows it without pyplot or a backend."""
    global _FIGURE_CLASS
    if _FIGURE_CLASS is None:
        try:
            from matplotlib.figure import Figure
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "ufm_coreg.viz needs matplotlib; install it with: pip install 'ufm-coreg[plots]'"
            ) from exc

        class UfmFigure(Figure):
            """A Figure on an Agg canvas that Jupyter displays as a PNG."""

            def _repr_png_(self) -> bytes:
                return _png_bytes(self)

        _FIGURE_CLASS = UfmFigure
    return _FIGURE_CLASS


def _new_figure(figsize: tuple[float, float]):
    """A Figure on an Agg canvas (no pyplot, no GUI backend, nothing global)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = _figure_class()(figsize=figsize, layout="constrained", dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png_bytes(fig) -> bytes:
    """The figure as PNG bytes, quantised to a 256-colour palette (Pillow, a matplotlib dependency):
    image-heavy figures stay at a few hundred KB without visible loss for these plots."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    buf.seek(0)
    out = io.BytesIO()
    with Image.open(buf) as im:
        im.convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(
            out, format="PNG", optimize=True)
    return out.getvalue()


def _finish(fig, path) -> Any:
    """Save ``fig`` as a PNG at ``path`` (when given) and return it."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(_png_bytes(fig))
        log.info("wrote %s", path)
    return fig


def _stretch(a: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> np.ndarray:
    """Percentile stretch of the finite values to [0, 1]; NaN where invalid."""
    a = np.asarray(a, dtype=np.float64)
    out = np.full(a.shape, np.nan)
    ok = np.isfinite(a)
    if not ok.any():
        return out
    p0, p1 = np.percentile(a[ok], [lo, hi])
    if p1 <= p0:
        p1 = p0 + 1.0
    out[ok] = np.clip((a[ok] - p0) / (p1 - p0), 0.0, 1.0)
    return out


def _equalize(a: np.ndarray) -> np.ndarray:
    """Rank (histogram) equalisation of the finite values to [0, 1]; NaN where invalid. Two images
    of the same scene with different radiometry (another band, gamma, sensor) get the same brightness
    distribution, so an overlay shows their geometric differences rather than their radiometric ones."""
    a = np.asarray(a, dtype=np.float64)
    out = np.full(a.shape, np.nan)
    ok = np.isfinite(a)
    n = int(ok.sum())
    if n == 0:
        return out
    v = a[ok]
    order = np.argsort(v, kind="stable")
    ranks = np.empty(n)
    ranks[order] = np.arange(n)
    # ties share their mean rank, so a constant image stays constant
    _, inv, counts = np.unique(v, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    out[ok] = (sums / counts)[inv] / max(n - 1, 1)
    return out


def _extent(shape, scale: float = 1.0) -> tuple[float, float, float, float]:
    """imshow extent (left, right, bottom, top) of an array of ``shape`` whose pixels are ``scale``
    full-resolution pixels wide, in 0-based pixel-centre coordinates of the full resolution."""
    h, w = shape[:2]
    return (-0.5, w * scale - 0.5, h * scale - 0.5, -0.5)


def _gray(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3:
        a = a[..., 0] if a.shape[-1] <= 4 else a[0]
    if a.ndim != 2:
        raise InputError(f"cannot show an array of shape {a.shape}; pass an H×W or H×W×C image")
    return a


# --------------------------------------------------------------------------------------------------
# decimated raster reads
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DisplayGrid:
    """A georeferenced pixel grid (the work grid or a raster's own): ``crs``, rasterio ``transform``
    (corner convention), ``width``, ``height``. Plots read rasters onto a decimated copy of it."""

    crs: Any
    transform: Any
    width: int
    height: int

    @classmethod
    def from_raster(cls, path) -> "DisplayGrid":
        import rasterio

        with rasterio.open(path) as src:
            return cls(src.crs, src.transform, src.width, src.height)

    @classmethod
    def from_dict(cls, d) -> "DisplayGrid":
        """From a report's grid entry or a :class:`~ufm_coreg.geo.grid.GridSpec`: ``crs_wkt`` (or
        ``crs``: WKT/EPSG string), ``transform`` (6 or 9 numbers, affine order a, b, c, d, e, f),
        ``width``, ``height``."""
        from affine import Affine
        from rasterio.crs import CRS

        get = d.get if isinstance(d, Mapping) else (lambda k, default=None: getattr(d, k, default))
        crs = get("crs_wkt") or get("crs")
        t = list(get("transform"))[:6]
        return cls(CRS.from_user_input(crs), Affine(*t), int(get("width")), int(get("height")))

    def crop(self, window) -> "DisplayGrid":
        """The sub-grid ``window`` = (col, row, width, height) in this grid's pixels (clipped to it)."""
        from affine import Affine

        c, r, w, h = (int(round(float(v))) for v in window)
        c0, r0 = max(0, c), max(0, r)
        c1, r1 = min(self.width, c + w), min(self.height, r + h)
        if c1 <= c0 or r1 <= r0:
            raise InputError(f"window {tuple(window)} lies outside the {self.width}×{self.height} grid; "
                             "give (col, row, width, height) inside it")
        a, b, cc, d, e, f_ = tuple(self.transform)[:6]
        t = Affine(a, b, cc + a * c0 + b * r0, d, e, f_ + d * c0 + e * r0)
        return DisplayGrid(self.crs, t, c1 - c0, r1 - r0)

    def decimated(self, max_size: int) -> tuple["DisplayGrid", float]:
        """The same footprint with at most ``max_size`` pixels per side, and the decimation factor."""
        f = max(1.0, max(self.width, self.height) / float(max_size))
        w, h = max(1, int(round(self.width / f))), max(1, int(round(self.height / f)))
        from affine import Affine

        a, b, c, d, e, f_ = tuple(self.transform)[:6]
        sx, sy = self.width / w, self.height / h
        t = Affine(a * sx, b * sy, c, d * sx, e * sy, f_)  # = transform · scale(sx, sy)
        return DisplayGrid(self.crs, t, w, h), sx


def read_display(source, band: int = 1, grid: DisplayGrid | None = None, max_size: int = 800):
    """Read one band for display, decimated to at most ``max_size`` pixels per side.

    ``source``: a raster path, or a numpy array (returned as float, decimated by striding).
    ``grid``: read the raster onto this grid (decimated; through a warped VRT when it is not the
    raster's own grid), e.g. the reference or work grid so that two rasters line up.
    Returns ``(array, scale)``: a float64 H×W array with NaN for nodata and the number of
    ``grid`` (or source) pixels per displayed pixel.
    """
    if isinstance(source, np.ndarray):
        a = _gray(source).astype(np.float64)
        step = max(1, int(math.ceil(max(a.shape) / float(max_size))))
        return a[::step, ::step], float(step)
    import rasterio
    from rasterio.enums import Resampling

    path = Path(source)
    if not path.exists():
        raise InputError(f"cannot plot {path}: the file does not exist; check the path")
    with rasterio.open(path) as src:
        if not 1 <= band <= src.count:
            raise InputError(f"{path} has {src.count} band(s), not band {band}; pick a band in 1..{src.count}")
        own = DisplayGrid(src.crs, src.transform, src.width, src.height)
        target = grid or own
        dgrid, scale = target.decimated(max_size)
        same = grid is None or (
            src.crs == target.crs and src.transform == target.transform
            and (src.width, src.height) == (target.width, target.height)
        )
        if same:
            arr = src.read(band, out_shape=(dgrid.height, dgrid.width), masked=True,
                           resampling=Resampling.average)
        else:
            from rasterio.vrt import WarpedVRT

            with WarpedVRT(src, crs=dgrid.crs, transform=dgrid.transform, width=dgrid.width,
                           height=dgrid.height, resampling=Resampling.bilinear,
                           src_nodata=src.nodata, nodata=np.nan, dtype="float32") as vrt:
                arr = vrt.read(band, masked=True)
    a = np.ma.filled(arr.astype(np.float64), np.nan)
    return a, float(scale)


def _get(d: Mapping, *keys, default=None):
    """First present key, allowing dotted paths ("inputs.moving.path")."""
    for k in keys:
        cur: Any = d
        for part in k.split("."):
            if isinstance(cur, Mapping) and part in cur:
                cur = cur[part]
            else:
                cur = None
                break
        if cur is not None:
            return cur
    return default


def _placeholder(ax, message: str) -> None:
    ax.text(0.5, 0.5, message, ha="center", va="center", fontsize=9, transform=ax.transAxes, wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])
