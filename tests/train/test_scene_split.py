"""The scene-disjoint split: the new sources (Volkov S1/S2, TNO thermal/visible, SEN12MS-CR and the
other georeferenced S1/S2 and band pairs) yield pairs of the right shapes, modalities and alignment,
the recipes read no scene of the split, and the evaluation set reads only the split's scenes."""
from __future__ import annotations

import numpy as np
import pytest

from _alignment import bounded_shift
from ufm_coreg.errors import ConfigError
from ufm_coreg.train.sources import build_source, build_sources, holdout_violations


def _need(root, folder):
    if not (root / folder).is_dir():
        pytest.skip(f"{folder} is absent from the shared data folder {root}; this test reads it")
    return root / folder


def _residual(view) -> float:
    """:func:`bounded_shift` between A and B resampled onto A by the view's ``H_ab``."""
    import cv2

    h, w = view.a.shape
    a, _ = view.a.read(0, 0, h, w)
    b, _ = view.b.read(0, 0, *view.b.shape)
    bw = cv2.warpPerspective(b, view.H_ab, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return bounded_shift(a, bw)


def test_volkov_source_pairs(shared_data):
    _need(shared_data, "more/volkov_s1s2_manual")
    src = build_source({"kind": "volkov", "name": "v"}, shared_data)
    assert src.modalities == ("optical", "sar")
    assert len(src.views) == 14  # the Los Angeles pairs flagged consistent
    for v in src.views:
        assert v.a.shape == v.b.shape == (512, 512)
        assert int(v.name.split("/")[1]) < 219  # no Texas pair (ids 219-294)
        np.testing.assert_allclose(v.H_ab[:2, :2], np.eye(2))
        assert np.abs(v.H_ab[:2, 2]).max() < 6  # the confirmed residual offsets are a few px
    res = [_residual(v) for v in src.views]
    assert np.median(res) < 2.0, res  # the images agree with the offsets they are given
    wider = build_source({"kind": "volkov", "flags": ["consistent", "agree_only"]}, shared_data)
    assert len(wider.views) == 14 + 28  # 29 agree_only pairs, one (050) at the MI search bound
    sar = build_source({"kind": "volkov", "use": "b"}, shared_data)
    assert sar.modalities == ("sar", "sar") and len(sar.views) == 69
    np.testing.assert_array_equal(sar.views[0].H_ab, np.eye(3))
    with pytest.raises(ConfigError, match="flags"):
        build_source({"kind": "volkov", "flags": ["unreliable"]}, shared_data)


def test_tno_source_pairs(shared_data):
    _need(shared_data, "more/tno_ir_vis")
    from ufm_coreg.datasets import TNO_VAL_SCENES, TNO_SCENES

    src = build_source({"kind": "tno"}, shared_data)
    assert src.modalities == ("optical", "thermal")
    ids = [v.name.split("/")[1] for v in src.views]
    assert ids == ["10", "14", "21"]  # training scenes whose offset check is <= 2 px
    assert not any(TNO_SCENES[i] in TNO_VAL_SCENES for i in ids)
    for v in src.views:
        assert v.a.shape == v.b.shape and min(v.a.shape) >= 256
    assert max(_residual(v) for v in src.views) < 3.0
    singles = build_source({"kind": "tno", "use": "b"}, shared_data)
    assert singles.modalities == ("thermal", "thermal") and len(singles.views) == 25 - 8


def test_georeferenced_s1s2_and_band_pairs(shared_data):
    """SEN12MS-CR, BigEarthNet (both polarisations, 10 m and 20 m bands) and Landsat band pairs."""
    _need(shared_data, "more/glfcr_sen12mscr")
    _need(shared_data, "s1s2/bigearthnet")
    g = build_source({"kind": "same_grid", "a": {"path": "more/glfcr_sen12mscr/s2_cloudfree/*.tif", "bands": [4],
                                                 "modality": "optical", "zero_is_nodata": True},
                      "b": {"path": "more/glfcr_sen12mscr/s1/*.tif", "bands": [1], "modality": "sar"}}, shared_data)
    assert g.modalities == ("optical", "sar") and len(g.views) == 2
    for v in g.views:
        assert v.a.shape == v.b.shape == (256, 256)
        np.testing.assert_allclose(v.H_ab, np.eye(3), atol=1e-9)
    be = build_source({"kind": "bigearthnet", "a": {"band": "B04", "modality": "optical"},
                       "b": {"band": "B11", "modality": "swir"}}, shared_data)
    assert len(be.views) == 4  # six patches less the two held out
    v = be.views[0]
    assert v.a.shape == (120, 120) and v.b.shape == (60, 60)
    np.testing.assert_allclose(v.H_ab, [[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1]], atol=1e-9)
    assert "35VPK" not in " ".join(x.name for x in be.views)
    vh = build_source({"kind": "bigearthnet", "a": {"band": "B04", "modality": "optical"},
                       "b": {"band": "VH", "modality": "sar"}, "patches": "val"}, shared_data)
    assert len(vh.views) == 2 and all("35VPK" in x.name for x in vh.views)


def test_holdout_refuses_validation_scenes(shared_data):
    _need(shared_data, "s1s2/sen1floods11")
    spec = {"kind": "same_grid", "name": "floods",
            "a": {"path": "s1s2/sen1floods11/S2/*_S2Hand.tif", "bands": [4], "modality": "optical"},
            "b": {"path": "s1s2/sen1floods11/S1/*_S1Hand.tif", "bands": [1], "modality": "sar"},
            "regions": [{"rows": [0.0, 0.5]}]}
    with pytest.raises(ConfigError, match="floods.*scene-disjoint"):
        build_sources([spec], shared_data, holdout="scene-disjoint")
    assert len(build_sources([spec], shared_data, holdout="none")) == 1
    with pytest.raises(ConfigError, match="holdout"):
        build_sources([spec], shared_data, holdout="crops")
    if (shared_data / "more/volkov_s1s2_manual").is_dir():
        texas = build_source({"kind": "volkov", "areas": ["texas"], "use": "a"}, shared_data)
        assert holdout_violations([texas], shared_data)


def test_recipes_read_no_validation_scene(shared_data, recipe_data):
    """One definition of the split: no file a packaged recipe reads is one of its scenes, and every
    file the scene-disjoint evaluation set reads is (SRIF Optical-SAR is never read at all)."""
    from pathlib import Path

    from ufm_coreg.datasets import scene_disjoint_files
    from ufm_coreg.eval.pairs import make_pair_set

    for folder in ("more/volkov_s1s2_manual", "more/tno_ir_vis", "s1s2/sen1floods11", "s1s2/bigearthnet",
                   "more/glfcr_sen12mscr"):
        _need(shared_data, folder)
    held = scene_disjoint_files(shared_data)
    trained: set[Path] = set()
    for cfg, data in recipe_data.values():
        assert cfg.data.holdout == "scene-disjoint"
        assert "scene-disjoint" in cfg.validation.sets
        for s in data.sources:
            for v in s.views:
                trained |= {Path(r.path).resolve() for r in (v.a, v.b)}
    assert not trained & held
    assert not any("Optical-SAR" in str(p) for p in trained)
    assert any("volkov_s1s2_manual" in str(p) for p in trained) and any("tno_ir_vis" in str(p) for p in trained)
    assert any("glfcr_sen12mscr" in str(p) for p in trained)
    specs = make_pair_set("scene-disjoint", root=shared_data, limit=1)
    for spec in specs:
        files = {Path(f).resolve() for f in spec.load().meta["files"]}
        assert files and files <= held, spec.id
