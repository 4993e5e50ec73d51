"""Small rasters for the trust tests (written to tmp_path; the real data stay in ../shared/data)."""
from __future__ import annotations

import pytest
from _trust_data import write_array


@pytest.fixture
def raster(tmp_path):
    """``raster(name, data, **kw)`` -> path of a GeoTIFF in tmp_path."""

    def make(name, data, **kw):
        return write_array(tmp_path / name, data, **kw)

    return make


@pytest.fixture(scope="session")
def landsat(shared_data):
    folder = shared_data / "landsat8_sentinel2" / "landsat8" / "small_full_data_cloudy"
    if not (folder / "l8_BQA.tif").exists():
        pytest.skip(f"{folder} has no l8_BQA.tif")
    return folder
