"""The content check's windows have a ground size: on a work grid coarser than the rasters they
shrink in work pixels, so a window does not merge the ground and what the GCPs followed (clouds and
their shadows) into one; a run whose windows contradict the warp is not told to try a coarser grid."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from ufm_coreg.geo.quality import QualityConfig, Verdict, content_check, suggest
from ufm_coreg.geo.reasons import Reason
from ufm_coreg.geo.similarity import (CONTENT_WINDOW_PX, MIN_CONTENT_WINDOW_PX, content_window_px,
                                      similarity_change)


@pytest.mark.parametrize("work_res, native_res, expected", [
    (30.0, 30.0, 128),     # the default grid: the coarser raster's pixels
    (90.0, 30.0, 43),      # three times coarser: the same 3.84 km of ground
    (60.0, 10.0, 32),      # 21 px would hold too few edges: the smallest window
    (15.0, 30.0, 128),     # a grid finer than the rasters: no larger window
    (None, 30.0, 128), (90.0, None, 128), (float("nan"), 30.0, 128)])
def test_content_window_px_keeps_the_ground_size(work_res, native_res, expected):
    assert content_window_px(work_res, native_res) == expected
    assert MIN_CONTENT_WINDOW_PX <= expected <= CONTENT_WINDOW_PX


def _field(size, seed):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 1.5) * 1000 + 5000


def _corner_wrong_pair():
    """A 192² reference tile whose content is aligned with the identity except in its 64² top-left
    corner, which the moving image shows 5 px lower (a cloud field displaced between two bands);
    the warp is the identity: right on the ground, wrong for the corner."""
    F = _field(320, 4)
    ref = F[64:256, 64:256].copy()
    mov = F[24:296, 24:296].copy()  # origin (-40, -40): mov[r, c] = F at work px (c - 40, r - 40)
    # the corner's content appears 5 px lower in the moving image
    mov[40 + 5: 40 + 5 + 64, 40: 40 + 64] = F[64: 128, 64: 128]
    return mov, np.ones(mov.shape, bool), ref, np.ones(ref.shape, bool)


def test_smaller_windows_see_a_wrong_corner_that_large_ones_average_away():
    mov, mv, ref, rv = _corner_wrong_pair()
    ident = lambda q: np.asarray(q, float)  # noqa: E731
    cfg = QualityConfig()
    large = similarity_change(mov, mv, (-40, -40), ref, rv, (0, 0), ident, search_px=10)
    small = similarity_change(mov, mv, (-40, -40), ref, rv, (0, 0), ident, search_px=10,
                              window_px=content_window_px(90.0, 30.0))
    cl, cs = content_check([large], cfg), content_check([small], cfg)
    assert len(large["windows"]) == 4 and cl["n_contradicted"] == 0
    assert len(small["windows"]) == 16 and all(w["window"][2] == 48 for w in small["windows"])
    assert cs["n_contradicted"] >= 1
    assert {tuple(w["offset_px"]) for w in cs["contradicted"]} == {(0.0, 5.0)}
    assert all(w["window"][0] < 64 and w["window"][1] < 64 for w in cs["contradicted"])
    # the rest of the tile agrees with the warp
    agree = [w for w in small["windows"] if w["window"][0] >= 64 or w["window"][1] >= 64]
    assert agree and all(w["offset_px"] == [0.0, 0.0] for w in agree)


def _verdict(reasons=(), warnings=()):
    return Verdict("refused" if reasons else "aligned-with-warnings", list(reasons), list(warnings),
                   {"coverage": {"hull_fraction": 0.4, "empty_quadrants": []}, "tiles": {"max_px": 0.1}},
                   False, "none" if reasons else "fitted")


@pytest.mark.parametrize("code, as_warning", [("content_contradicts_warp", False),
                                               ("some_windows_contradict_warp", True)])
def test_no_coarser_grid_when_the_content_contradicts_the_warp(code, as_warning):
    ctx = {"modalities": ["thermal", "optical"], "work_res": 90.0, "masks": False, "matcher": "auto"}
    r = Reason(code, "the image content contradicts the warp", n_contradicted=2, n_windows=25)
    v = _verdict(warnings=[r]) if as_warning else _verdict(reasons=[r])
    got = [s.code for s in suggest(v, ctx)]
    assert "coarser_work_resolution" not in got and got[0] == "mask_clouds"
    other = Reason("held_out_misfit", "held-out GCPs miss", kind="shift", rmse_px=3.0, maximum_px=2.0)
    got = [s.code for s in suggest(_verdict(reasons=[other]), ctx)]
    assert got[0] == "coarser_work_resolution" and suggest(_verdict(reasons=[other]), ctx)[0].data == {
        "work_resolution": 180.0}
