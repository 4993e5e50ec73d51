"""Helpers for the QGIS tests: small GeoTIFFs written with QGIS's own GDAL, and an independent
sub-pixel shift estimate (upsampled phase correlation) to check alignment without the engine.

Pixel convention as in DESIGN.md: x = column, y = row; a shift ``d`` means the content that lies
at ``p`` in the first image appears at ``p + d`` in the second.
"""
from __future__ import annotations

import numpy as np
from osgeo import gdal, osr
from qgis.core import QgsProcessingFeedback

gdal.UseExceptions()


class RecordingFeedback(QgsProcessingFeedback):
    """Keeps every progress value and message; cancels after ``cancel_after`` progress updates."""

    def __init__(self, cancel_after=None):
        super().__init__()
        self.values, self.infos, self.warnings, self.errors, self.texts = [], [], [], [], []
        self.cancel_after = cancel_after

    def setProgress(self, value):  # noqa: N802
        self.values.append(value)
        super().setProgress(value)
        if self.cancel_after is not None and len(self.values) >= self.cancel_after:
            self.cancel()

    def setProgressText(self, text):  # noqa: N802
        self.texts.append(text)

    def pushInfo(self, info):  # noqa: N802
        self.infos.append(info)

    def pushWarning(self, warning):  # noqa: N802
        self.warnings.append(warning)

    def reportError(self, error, fatalError=False):  # noqa: N802
        self.errors.append(error)


def write_tif(path, array, geotransform, epsg=32616, nodata=None):
    """Write a (H, W) or (B, H, W) array as a GeoTIFF; returns the path as str."""
    arr = np.asarray(array)
    if arr.ndim == 2:
        arr = arr[None]
    dtype = {np.dtype("uint8"): gdal.GDT_Byte, np.dtype("uint16"): gdal.GDT_UInt16,
             np.dtype("float32"): gdal.GDT_Float32, np.dtype("float64"): gdal.GDT_Float64}[arr.dtype]
    ds = gdal.GetDriverByName("GTiff").Create(str(path), arr.shape[2], arr.shape[1], arr.shape[0], dtype)
    ds.SetGeoTransform(tuple(geotransform))
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(epsg)
    ds.SetProjection(srs.ExportToWkt())
    for i, band in enumerate(arr, start=1):
        b = ds.GetRasterBand(i)
        b.WriteArray(band)
        if nodata is not None:
            b.SetNoDataValue(nodata)
    ds.FlushCache()
    ds = None  # release the dataset now (a live dataset at exitQgis crashes the process)
    return str(path)


def read_band(path, band=1):
    """(array float64, geotransform, nodata) of one band; the dataset is closed before returning."""
    ds = gdal.Open(str(path))
    try:
        b = ds.GetRasterBand(band)
        return b.ReadAsArray().astype(np.float64), ds.GetGeoTransform(), b.GetNoDataValue()
    finally:
        ds = None


def fourier_shift(image, dx, dy):
    """``image`` with its content moved by (+dx, +dy) pixels (periodic, band-limited)."""
    h, w = image.shape
    ky = np.fft.fftfreq(h)[:, None]
    kx = np.fft.fftfreq(w)[None, :]
    spec = np.fft.fft2(image) * np.exp(-2j * np.pi * (kx * dx + ky * dy))
    return np.real(np.fft.ifft2(spec))


def _upsampled_dft(data, region, upsample, offsets):
    """DFT of ``data`` on a ``region``-sized grid upsampled ``upsample`` times around ``offsets``
    (Guizar-Sicairos et al. 2008, matrix-multiply DFT)."""
    h, w = data.shape
    col_k = np.exp((-2j * np.pi / (w * upsample)) *
                   np.outer(np.fft.ifftshift(np.arange(w)) - w // 2, np.arange(region) - offsets[1]))
    row_k = np.exp((-2j * np.pi / (h * upsample)) *
                   np.outer(np.arange(region) - offsets[0], np.fft.ifftshift(np.arange(h)) - h // 2))
    return row_k @ data @ col_k


def estimate_shift(first, second, upsample=100, lowpass_px=None):
    """Sub-pixel (dx, dy) such that content at p in ``first`` is at p + d in ``second``.

    Phase correlation, refined by an upsampled DFT. ``lowpass_px`` weights the whitened
    cross-power spectrum with a Gaussian of that spatial sigma, so that the estimate measures the
    geometric (low-frequency) displacement: plain phase correlation weights every frequency
    alike and so also sees the phase error a resampling kernel makes near Nyquist.
    """
    a = np.asarray(first, np.float64)
    b = np.asarray(second, np.float64)
    win = np.outer(np.hanning(a.shape[0]), np.hanning(a.shape[1]))
    fa = np.fft.fft2((a - a.mean()) * win)
    fb = np.fft.fft2((b - b.mean()) * win)
    cross = fb * np.conj(fa)
    cross /= np.maximum(np.abs(cross), 1e-12)
    if lowpass_px:
        ky = np.fft.fftfreq(a.shape[0])[:, None]
        kx = np.fft.fftfreq(a.shape[1])[None, :]
        cross *= np.exp(-2.0 * np.pi ** 2 * lowpass_px ** 2 * (kx ** 2 + ky ** 2))
    corr = np.abs(np.fft.ifft2(cross))
    peak = np.array(np.unravel_index(np.argmax(corr), corr.shape), dtype=np.float64)
    shape = np.array(a.shape)
    peak[peak > shape // 2] -= shape[peak > shape // 2]
    region = int(np.ceil(upsample * 1.5))
    centre = np.fix(region / 2.0)
    offsets = centre - peak * upsample
    up = np.abs(_upsampled_dft(np.conj(cross), region, upsample, offsets))
    fine = np.array(np.unravel_index(np.argmax(up), up.shape), dtype=np.float64)
    shift = peak + (fine - centre) / upsample
    dy, dx = shift
    return float(dx), float(dy)
