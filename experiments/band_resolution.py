"""Study tool: the effective resolution of a band, the detail it really carries, measured from its pixels
(not used by the engine: docs/trust.md, "A thermal band against a reflective one over clouds").

A band can be delivered on a finer grid than its content: Landsat-8 thermal B10 (100 m) on the 30 m
grid, Sentinel-2 60 m bands resampled to 10 m, MODIS or ECOSTRESS products on a finer map grid. Two
measurements of a sample of the band at its own pixel size tell it, whatever the sensor:

- **Correlation width** (:func:`correlation_width`): the lag, in pixels, at which the normalised
  autocorrelation of the band's first differences falls to one half (mean of the row and the column
  direction). It is the inverse bandwidth of the band's whitened power spectrum (Wiener-Khinchin:
  the differences' autocorrelation is the transform of ``f² P(f)``), so a band without energy above a
  fraction ``1/k`` of the Nyquist frequency has a width about ``k`` times that of a band sharp at its
  grid. A band interpolated smoothly (bilinear, cubic, an optical transfer function wider than the
  pixel) shows it. Measured on bands at their own resolution (Landsat-8 B2-B9, Sentinel-2 B05, B8A,
  B11, Sentinel-1 VV, Sentinel-2 10 m bands): 0.6-1.0 px; Landsat-8 B10/B11 on their 30 m grid:
  2.2-2.4 px (100 m content).
- **Repeat factor** (:func:`repeat_factor`): a band up-sampled by nearest neighbour repeats each
  value over a block of ``k`` pixels; its first differences are zero except on one pixel in ``k``.
  The factor is ``1 / (1 - z)``, ``z`` the share of zero differences where the value does change
  within a few pixels (flat water or saturation is not counted), geometric mean of the row and the
  column direction. Natural content repeats few values (factor ~1; 1.0-1.3 measured, the higher
  on a grid reprojected by nearest neighbour, Sen1Floods11's 10 m bands); Sen1Floods11's 20 m and
  60 m bands on its 10 m grid: 2-2.5 and 6-7.

:func:`effective_factor` combines them: ``max(width / SHARP_WIDTH, repeat)``, the band's content
resolution in units of its pixel size. :func:`measure_band` reads a sample at the band's own pixel size.
"""
from __future__ import annotations

import numpy as np

__all__ = ["SHARP_WIDTH", "COARSE_FACTOR", "SAMPLE_SIDE", "correlation_width", "repeat_factor",
           "effective_factor", "measure_band"]

#: correlation width (px) of a band sampled at its own resolution (0.6-1.0 measured; 0.5 for
#: uncorrelated differences): the unit of :func:`effective_factor`
SHARP_WIDTH = 0.7
#: a band counts as coarser than its grid from this effective factor on
COARSE_FACTOR = 2.0
#: side (px) of the sample :func:`measure_band` reads at the band's own pixel size
SAMPLE_SIDE = 1024
#: the longest correlation width measured (px); wider is reported as this
MAX_WIDTH = 48.0
#: repeat factor: only pixels whose value changes within this many pixels count (flat areas do not)
_REPEAT_SPAN = 16
#: fewest valid differences of a direction for a measurement
_MIN_PAIRS = 256


def _differences(img: np.ndarray, valid: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """(first differences along ``axis``, where both of their pixels are valid)."""
    d = np.diff(img, axis=axis)
    ok = valid[1:] & valid[:-1] if axis == 0 else valid[:, 1:] & valid[:, :-1]
    return d, ok


def correlation_width(image: np.ndarray, valid: np.ndarray | None = None) -> float | None:
    """Lag (px) at which the autocorrelation of the first differences of ``image`` (H, W) falls to
    0.5, mean of the rows' and the columns' direction (linear interpolation between lags; at most
    :data:`MAX_WIDTH`). ``valid``: (H, W) bool, None for all finite pixels. None when the sample has no
    varying valid differences in either direction."""
    img = np.asarray(image, np.float64)
    ok_px = np.isfinite(img) if valid is None else (np.asarray(valid, bool) & np.isfinite(img))
    if not ok_px.any():
        return None
    img = np.where(ok_px, img, 0.0)
    widths = []
    for axis in (0, 1):
        d, ok = _differences(img, ok_px, axis)
        if ok.sum() < _MIN_PAIRS:
            continue
        d = np.where(ok, d - d[ok].mean(), 0.0)
        if not np.any(d):
            continue
        n = int(min(MAX_WIDTH + 2, d.shape[axis] - 1))
        if n < 2:
            continue
        # the lag along ``axis`` at lag 0 across it: 1-D correlations of every line, summed (zero
        # padded by the longest lag: the linear, not the circular, correlation)
        m = d.shape[axis] + n
        spec = np.fft.rfft(d, n=m, axis=axis)
        prof = np.fft.irfft((np.abs(spec) ** 2).sum(axis=1 - axis), n=m)[:n]
        prof = prof / prof[0]
        below = np.flatnonzero(prof < 0.5)
        if not below.size:
            widths.append(float(MAX_WIDTH))
            continue
        i = int(below[0])
        widths.append(float(i - 1 + (prof[i - 1] - 0.5) / (prof[i - 1] - prof[i])))
    return float(np.mean(widths)) if widths else None


def repeat_factor(image: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Pixels per changing pixel of ``image`` (module docstring), geometric mean of the row and the
    column direction: ``1 / (1 - z)`` with ``z`` the share of zero first differences among the
    pixels whose value changes within :data:`_REPEAT_SPAN` px (flat areas wider than that, water or
    saturation, are not counted); 1.0 for content not repeated in blocks."""
    img = np.asarray(image, np.float64)
    ok_px = np.isfinite(img) if valid is None else (np.asarray(valid, bool) & np.isfinite(img))
    img = np.where(ok_px, img, 0.0)
    factors = []
    for axis in (0, 1):
        d, ok = _differences(img, ok_px, axis)
        span = _REPEAT_SPAN
        if img.shape[axis] <= span + 1:
            continue
        far = np.abs(np.take(img, np.arange(span, img.shape[axis]), axis) -
                     np.take(img, np.arange(img.shape[axis] - span), axis)) > 0
        okf = np.take(ok_px, np.arange(span, img.shape[axis]), axis) & np.take(ok_px, np.arange(img.shape[axis] - span), axis)
        d, ok = np.take(d, np.arange(far.shape[axis]), axis), np.take(ok, np.arange(far.shape[axis]), axis)
        counted = ok & okf & far
        if counted.sum() < _MIN_PAIRS:
            continue
        z = float((d[counted] == 0).mean())
        factors.append(1.0 / max(1.0 - z, 1e-3))
    return float(np.sqrt(np.prod(factors))) if len(factors) == 2 else 1.0


def effective_factor(image: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """``{"factor", "width_px", "repeat"}``: the band's content resolution in its own pixels
    (``max(width / SHARP_WIDTH, repeat)``, at least 1), from its correlation width and repeat factor."""
    width = correlation_width(image, valid)
    rep = repeat_factor(image, valid)
    factor = max(1.0, rep, (width or 0.0) / SHARP_WIDTH)
    return {"factor": round(float(factor), 3), "width_px": None if width is None else round(width, 3),
            "repeat": round(rep, 3)}


def measure_band(path, bands, centre=None, side: int = SAMPLE_SIDE) -> dict:
    """:func:`effective_factor` of ``bands`` (1-based; composites averaged) of the raster at ``path``,
    on a window of at most ``side`` px at its own pixel size around ``centre`` (native pixel
    coordinates (x, y); None: the raster's centre), its nodata and masks honoured; plus ``res``, the
    raster's pixel size."""
    import rasterio
    from rasterio.windows import Window

    from ufm_coreg.geo.raster import valid_mask

    with rasterio.open(path) as src:
        cx, cy = (src.width / 2.0, src.height / 2.0) if centre is None else centre
        w, h = min(side, src.width), min(side, src.height)
        c0 = int(np.clip(round(cx - w / 2.0), 0, src.width - w))
        r0 = int(np.clip(round(cy - h / 2.0), 0, src.height - h))
        win = Window(c0, r0, w, h)
        idx = list(bands)
        data = src.read(idx, window=win)
        masks = src.read_masks(idx, window=win)
        res = float(abs(src.res[0]))
    valid = valid_mask(data, masks)
    out = effective_factor(data.astype(np.float64).mean(axis=0), valid)
    return {**out, "res": res}
