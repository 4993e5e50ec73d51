"""experiments/band_resolution.py: the effective resolution of a band, measured from its pixels."""
from __future__ import annotations

import numpy as np
import pytest

from _experiments import load_experiment

_res = load_experiment("band_resolution")
COARSE_FACTOR = _res.COARSE_FACTOR
correlation_width = _res.correlation_width
effective_factor = _res.effective_factor
measure_band = _res.measure_band
repeat_factor = _res.repeat_factor


def _scene(n: int = 384, seed: int = 0) -> np.ndarray:
    """A sharp synthetic scene: a 1/f² power-law field plus step-edged fields (area-averaged from a
    4× finer grid, as a sensor integrates its pixel)."""
    import cv2

    rng = np.random.default_rng(seed)
    m = 4 * n
    fy, fx = np.fft.fftfreq(m)[:, None], np.fft.fftfreq(m)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    field = np.fft.ifft2(np.fft.fft2(rng.normal(size=(m, m))) / f).real
    blocks = cv2.resize(rng.uniform(0, 1, (m // 64, m // 64)), (m, m), interpolation=cv2.INTER_NEAREST)
    fine = field / field.std() + 2.0 * blocks
    return fine.reshape(n, 4, n, 4).mean(axis=(1, 3))


def _coarse(img: np.ndarray, k: int, interpolation) -> np.ndarray:
    """``img`` integrated over ``k``-px pixels and delivered back on its own grid."""
    import cv2

    n = img.shape[0] - img.shape[0] % k
    low = img[:n, :n].reshape(n // k, k, n // k, k).mean(axis=(1, 3))
    return cv2.resize(low.astype(np.float32), (n, n), interpolation=interpolation).astype(np.float64)


def test_a_sharp_band_is_not_coarse():
    m = effective_factor(_scene())
    assert m["factor"] < 1.5, m
    assert 0.45 <= m["width_px"] <= 1.0, m
    assert m["repeat"] < 1.1, m


@pytest.mark.parametrize("k", [3, 4])
def test_a_band_blurred_to_a_third_of_its_grid_is_measured_coarse(k):
    import cv2

    m = effective_factor(_coarse(_scene(), k, cv2.INTER_CUBIC))
    assert m["factor"] >= COARSE_FACTOR, m
    assert 0.7 * k <= m["factor"] <= 1.4 * k, m  # about its content's pixel size


def test_nearest_neighbour_upsampling_is_a_repeat_factor():
    import cv2

    img = _coarse(_scene(), 6, cv2.INTER_NEAREST)
    m = effective_factor(img)
    assert 5.0 <= m["repeat"] <= 7.0, m
    assert m["factor"] == m["repeat"]
    # flat areas (water, saturation) are not taken for repeated pixels
    sharp = _scene()
    sharp[:, : sharp.shape[1] // 2] = 0.0
    assert repeat_factor(sharp) < 1.2


def test_invalid_pixels_are_ignored():
    import cv2

    img = _coarse(_scene(), 3, cv2.INTER_CUBIC)
    valid = np.ones(img.shape, bool)
    valid[60:200, 100:300] = False
    img_bad = img.copy()
    img_bad[~valid] = np.nan
    w_all = correlation_width(img)
    w_masked = correlation_width(img_bad, valid)
    assert w_masked == pytest.approx(w_all, abs=0.15)
    assert correlation_width(np.full((64, 64), np.nan)) is None


def test_measure_band_reads_a_native_window(tmp_path):
    import cv2
    import rasterio
    from rasterio.transform import from_origin

    img = _coarse(_scene(384), 4, cv2.INTER_CUBIC).astype(np.float32)
    img[:40] = -9999.0  # nodata rows are not measured
    path = tmp_path / "coarse.tif"
    with rasterio.open(path, "w", driver="GTiff", width=img.shape[1], height=img.shape[0], count=1,
                      dtype="float32", crs="EPSG:32633", transform=from_origin(500000, 5000000, 30, 30),
                      nodata=-9999.0) as dst:
        dst.write(img, 1)
    m = measure_band(path, (1,), side=256)
    assert m["res"] == 30.0
    assert m["factor"] >= 0.7 * 4, m
