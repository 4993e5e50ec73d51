"""The aligned scene is written window by window: the writer's peak memory does not grow with the scene.

Measured with ``tracemalloc`` (numpy's arrays are traced; GDAL's block cache is not, and is bounded
separately by ``gdal_cache_mb``). The benchmark ``benchmarks/bench_scale_dask.py`` measures the
whole process (RSS) on scenes up to 10,980² px.
"""
from __future__ import annotations

import tracemalloc

import numpy as np

from ufm_coreg.geo.grid import GridSpec
from ufm_coreg.geo.raster import gdal_env, open_raster
from ufm_coreg.geo.transforms import fit_transform
from ufm_coreg.geo.warp import AtomicOutputs, write_aligned


def _scene(path, size):
    from ufm_coreg.demo import write_synthetic

    write_synthetic(path, size, size, None, 0, noise=0.0)
    return str(path)


def _peak_write(src, tmp_path, name, block=256):
    grid = GridSpec.of_raster(open_raster(src))
    p = np.array([[0.0, 0.0], [100.0, 50.0], [20.0, 80.0]])
    T = fit_transform("shift", p, p + [2.25, -1.5])
    with gdal_env(16), AtomicOutputs() as outs:
        tracemalloc.start()
        try:
            summary = write_aligned(src, grid, grid, T, tmp_path / name, outs, "cubic", "GTiff", {}, block)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        outs.commit()
    return peak, summary


def test_writer_peak_memory_is_flat_in_the_scene_size(tmp_path):
    small = _scene(tmp_path / "s.tif", 768)
    large = _scene(tmp_path / "l.tif", 2304)  # 9× the pixels
    peak_s, sum_s = _peak_write(small, tmp_path, "s_out.tif")
    peak_l, sum_l = _peak_write(large, tmp_path, "l_out.tif")
    assert sum_s["blocks"] == 9 and sum_l["blocks"] == 81
    scene_bytes = 2304 * 2304 * 2
    assert peak_l < 1.25 * peak_s + 2**20, (peak_s, peak_l)  # flat, not 9×
    assert peak_l < scene_bytes, (peak_l, scene_bytes)  # never the whole scene (uint16) at once
    # and it wrote the shifted scene: output pixel p shows moving pixel T(p) = p + (2.25, -1.5)
    import rasterio

    with rasterio.open(large) as a, rasterio.open(tmp_path / "l_out.tif") as b:
        src = a.read(1, window=((998, 1010), (1000, 1012))).astype(float)
        out = b.read(1, window=((1000, 1008), (1000, 1008))).astype(float)
    # out[r, c] ≈ src at (row r - 1.5, col c + 2.25): compare with a bilinear sample of src
    rr, cc = np.mgrid[0:8, 0:8]
    y, x = rr + 2 - 1.5, cc + 2.25
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    fy, fx = y - y0, x - x0
    bil = (src[y0, x0] * (1 - fy) * (1 - fx) + src[y0, x0 + 1] * (1 - fy) * fx + src[y0 + 1, x0] * fy * (1 - fx)
           + src[y0 + 1, x0 + 1] * fy * fx)
    assert np.abs(out - bil).mean() < 0.02 * (src.max() - src.min() + 1)
