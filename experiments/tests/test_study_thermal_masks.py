"""experiments/study_thermal_masks.py: each variant's masks follow its rule, on a small raster pair."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from _experiments import load_experiment


@pytest.fixture(scope="module")
def study():
    return load_experiment("study_thermal_masks")


def _raster(path, data):
    import rasterio
    from rasterio.transform import from_origin

    with rasterio.open(path, "w", driver="GTiff", width=data.shape[1], height=data.shape[0], count=1,
                       dtype="float32", crs="EPSG:32616", transform=from_origin(0, 0, 30, 30), nodata=-9999.0) as dst:
        dst.write(data.astype(np.float32), 1)
    return str(path)


def _read(path):
    import rasterio

    with rasterio.open(path) as ds:
        return ds.read(1)


def test_masks_follow_their_rules(study, tmp_path):
    rng = np.random.default_rng(0)
    red = rng.normal(100, 5, (80, 90))
    red[20:30, 20:30] = 400  # a bright cloud in red
    th = rng.normal(300, 2, (80, 90))
    th[50:60, 40:50] = 250  # a cold cloud elsewhere in the thermal band
    prep = SimpleNamespace(reference=_raster(tmp_path / "ref.tif", red), moving=_raster(tmp_path / "mov.tif", th))
    own = study.options("own-2", prep, tmp_path, tmp_path)
    ref_ok, mov_ok = _read(own["reference_mask"]), _read(own["moving_mask"])
    assert ref_ok[25, 25] == 0 and ref_ok[55, 45] == 1 and ref_ok[18, 25] == 0  # grown by 2 px
    assert mov_ok[55, 45] == 0 and mov_ok[25, 25] == 1
    same = study.options("same-2", prep, tmp_path, tmp_path)
    assert same["reference_mask"] == same["moving_mask"]
    assert study.options("res-90", prep, tmp_path, tmp_path) == {"work_resolution": 90.0}
    assert study.options("none", prep, tmp_path, tmp_path) == {}
    with pytest.raises(ValueError):
        study.options("bogus", prep, tmp_path, tmp_path)


def test_smooth_fill_hides_the_holes_and_is_undone(study):
    import ufm_coreg.matching.structural as structural
    import ufm_coreg.modalities as modalities

    rng = np.random.default_rng(1)
    img = rng.random((64, 64)).astype(np.float32)
    valid = np.ones(img.shape, bool)
    valid[20:40, 20:40] = False
    plain = modalities.normalize(img, "optical", valid)
    assert np.all(plain[~valid] == 0.0)
    with study.smooth_fill():
        filled = modalities.normalize(img, "optical", valid)
        feats = structural.cfog_features(filled, valid)
    assert 0.3 < float(filled[30, 30]) < 0.7  # the neighbourhood's level, not 0
    assert np.abs(feats[:, 30, 30]).sum() > 0  # features computed inside the hole too
    assert modalities.normalize is not None and structural.cfog_features.__name__ == "cfog_features"
    np.testing.assert_array_equal(modalities.normalize(img, "optical", valid), plain)
