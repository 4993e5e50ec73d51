"""The engine's pipeline: ``ufm_coreg.api`` is a facade over ``ufm_coreg.engine``, and one run of the
stages fills in every part of the run state (each stage sets its own fields)."""
from __future__ import annotations

import numpy as np
import pytest


def test_the_api_is_the_engines_facade():
    import ufm_coreg
    from ufm_coreg import api, engine
    from ufm_coreg.engine import plan, result, run

    assert api.coregister is run.coregister and api.apply_solution is run.apply_solution
    assert api.CoregResult is result.CoregResult is ufm_coreg.CoregResult is engine.CoregResult
    assert api.resolve_matcher is plan.resolve_matcher and api.resolve_modality is plan.resolve_modality
    assert api.SUMMARY_PROTOCOL == result.SUMMARY_PROTOCOL == 1


@pytest.fixture(scope="module")
def small_pair(tmp_path_factory):
    from ufm_coreg.demo import make_demo_pair

    return make_demo_pair(tmp_path_factory.mktemp("stages"), size=256)


def _state(pair, out, **overrides):
    from ufm_coreg.engine.state import RunState, Timer, make_config
    from ufm_coreg.progress import NullReporter

    cfg = make_config(None, {"matcher": "classical", **overrides})
    return RunState(cfg, NullReporter(), Timer(), pair.moving, pair.reference, out, None, None)


@pytest.mark.slow  # 3.9 s measured
def test_each_stage_fills_in_its_part_of_the_run_state(small_pair, tmp_path):
    from ufm_coreg.engine import fit, gcps, masks, match, plan, verdict, write
    from ufm_coreg.geo.gcps import GCPSet
    from ufm_coreg.geo.transforms import Transform

    s = _state(small_pair, tmp_path / "a.tif")
    plan.open_inputs(s)
    assert s.mov.path == small_pair.moving and set(s.targets) == {"raster", "report", "points", "gcps"}
    assert s.grid is None  # the next stage's
    plan.plan_tiles(s)
    assert (s.grid.width, s.grid.height) == (256, 256) and len(s.selected) == len(s.tiles) == 1
    assert s.tiles[0].width == min(256, s.cfg.tiling.tile_size)
    plan.choose_matcher(s)
    assert s.matcher_name == "classical" and s.modalities == ("optical", "optical") and s.spec.name == "classical"
    masks.prepare_masks(s)
    # the default cloud screen looked at this same-content pair and masked nothing (its bright areas
    # move with the scene): the decision is recorded, no side has a mask
    assert s.masks.paths == {"moving": None, "reference": None}, s.masks
    assert s.masks.report["cloud_screen"]["motion_px"] < 0.3, s.masks.report
    assert s.min_valid_of == {s.tiles[0].id: s.cfg.tiling.min_valid}
    match.search_offset(s)
    assert s.offset == (0, 0) and s.warp is None and s.coarse["mode"] == "auto"
    match.match_tiles(s)
    assert set(s.results) == {s.tiles[0].id} and s.results[s.tiles[0].id].n_matches > 0
    match.search_pairs(s)
    assert s.pair_searched == []  # not UFM
    gcps.collect_gcps(s)
    assert s.n_raw == s.results[s.tiles[0].id].n_matches and s.kept is s.raw and s.stages == []
    gcps.filter_gcps(s)
    assert 3 <= len(s.kept) <= len(s.uncapped) <= s.n_raw and s.stages[-1]["name"] == "de-duplication"
    fit.fit_transform(s)
    assert isinstance(s.T, Transform) and s.fit_rep["chosen"] == s.T.kind
    fit.reject_outliers(s)
    assert isinstance(s.final, GCPSet) and s.stages[-1]["name"] == "model rejection"
    np.testing.assert_allclose(s.accuracy["mean_shift_px"], [-3.3, 2.6], atol=0.3)
    verdict.decide(s)
    assert s.verdict.status == "aligned" and s.applied is s.T and not s.refused
    assert s.report["status"] == "aligned" and s.report["gcps"]["n_final"] == len(s.final)
    assert not (tmp_path / "a.tif").exists()  # nothing is written before the last stage
    write.write_outputs(s)
    assert set(s.written) == {"raster", "report", "points", "gcps"}
    assert all((tmp_path / p).exists() for p in ("a.tif", "a.report.json", "a.points", "a.gcps.gpkg"))


def test_the_stages_in_order_give_what_coregister_gives(small_pair, tmp_path):
    from ufm_coreg.api import coregister
    from ufm_coreg.engine.run import run_stages

    s = _state(small_pair, None)
    staged = run_stages(s)
    direct = coregister(small_pair.moving, small_pair.reference, matcher="classical")
    assert staged.status == direct.status == "aligned" and staged.outputs == direct.outputs == {}
    np.testing.assert_array_equal(staged.gcps.mov_xy, direct.gcps.mov_xy)
    assert staged.transform.to_dict() == direct.transform.to_dict()
