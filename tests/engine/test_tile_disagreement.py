"""Tiles whose matches disagree with their neighbours: the test on tile displacements
(``ufm_coreg.geo.filtering.neighbour_disagreement``) and the engine's pair-level search of such a tile
(``ufm_coreg.engine.match.search_pairs``, UFM only), with its entry in the run report."""
from __future__ import annotations

import numpy as np
import pytest

from ufm_coreg.geo.filtering import (MIN_TILE_NEIGHBOURS, TILE_DISAGREEMENT_MIN_PX, FilterConfig,
                                     neighbour_disagreement, tile_medians)
from ufm_coreg.geo.gcps import GCPSet


def _field(xy, size):
    """A 0.3° rotation, a 0.2 % scale and a (1.3, -0.8) px shift about the scene centre: the displacement
    changes by about 3 px from one 512-px tile to the next at the scene's corners."""
    c = np.array([size / 2.0, size / 2.0])
    a = np.radians(0.3)
    m = 1.002 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (xy - c) @ m.T + c + np.array([1.3, -0.8]) - xy


def _scene(n_side=5, tile=512, per_tile=60, displaced=None, seed=0, noise=0.3):
    """GCPs of ``n_side``² tiles following :func:`_field` with ``noise`` px of scatter; ``displaced``:
    tile id -> a displacement added to all its matches (a matcher locked onto the wrong place)."""
    rng = np.random.default_rng(seed)
    size = n_side * tile
    sets = []
    for tid in range(n_side * n_side):
        r, c = divmod(tid, n_side)
        ref = rng.uniform(0, tile, (per_tile, 2)) + [c * tile, r * tile]
        mov = ref + _field(ref, size) + rng.normal(scale=noise, size=ref.shape)
        mov += np.asarray((displaced or {}).get(tid, (0.0, 0.0)))
        sets.append(GCPSet(ref, mov, np.full(per_tile, 0.8), np.full(per_tile, 0.5), np.full(per_tile, tid)))
    return GCPSet.concat(sets)


def test_a_displaced_tile_disagrees_and_its_neighbours_do_not():
    for tid in (12, 0, 4):  # the centre and two corners (neighbours on one side only)
        out = neighbour_disagreement(_scene(displaced={tid: (6.0, -4.0)}))
        assert out["n_tested"] == 25 and out["disagreeing"] == [tid], (tid, out["disagreeing"])
        row = out["tiles"][tid]
        # the prediction is the field's, not the displaced tile's: the trimmed affine left it out
        assert row["deviation_px"] == pytest.approx(np.hypot(6.0, -4.0), abs=0.4), row
        assert row["limit_px"] == TILE_DISAGREEMENT_MIN_PX
        others = [r["deviation_px"] for t, r in out["tiles"].items() if t != tid]
        assert max(others) < 0.5, sorted(others)[-3:]


def test_a_smooth_field_across_tiles_is_no_disagreement():
    out = neighbour_disagreement(_scene())
    assert out["n_tested"] == 25 and out["disagreeing"] == []
    assert max(r["deviation_px"] for r in out["tiles"].values()) < 0.3
    # two displaced tiles: both found, the larger disagreement first
    out = neighbour_disagreement(_scene(displaced={7: (0.0, 5.0), 18: (-9.0, 2.0)}))
    assert out["disagreeing"] == [18, 7], out["disagreeing"]


def test_a_tile_is_tested_only_with_enough_neighbours_and_matches():
    g = _scene(n_side=3, displaced={8: (8.0, 8.0)})
    assert neighbour_disagreement(g)["disagreeing"] == [8]
    # six tiles with a displacement: each has the five neighbours it needs; five tiles: none has
    six = g.subset(np.isin(g.tile_id, [0, 2, 4, 6, 7, 8]))
    assert MIN_TILE_NEIGHBOURS == 5 and neighbour_disagreement(six)["disagreeing"] == [8]
    none = {"n_tested": 0, "sigma_px": None, "tiles": {}, "disagreeing": []}
    assert neighbour_disagreement(g.subset(np.isin(g.tile_id, [0, 2, 4, 6, 8]))) == none
    # two rows of three with a corner displaced: the other tile of its row cannot tell which of the two
    # is off, the spread of the deviations widens every limit, and no tile is named
    assert neighbour_disagreement(g.subset(g.tile_id >= 3))["disagreeing"] == []
    assert neighbour_disagreement(_scene(n_side=2, displaced={3: (8.0, 8.0)})) == none
    # a tile needs tile_min_points confident matches of its own; low-confidence matches do not count
    weak = GCPSet(g.ref_xy, g.mov_xy, np.where(g.tile_id == 8, 0.1, g.confidence), g.sigma2, g.tile_id)
    assert sorted(tile_medians(weak)) == list(range(8))
    out = neighbour_disagreement(weak)
    assert out["n_tested"] == 8 and 8 not in out["tiles"] and out["disagreeing"] == []
    assert tile_medians(g, FilterConfig(tile_min_points=61)) == {}


def test_a_scattered_tile_has_a_wider_limit():
    """A tile's own standard error widens its limit: 12 matches scattered by 15 px whose median lies 5 px off
    is no evidence of a disagreement."""
    g = _scene()
    g = g.subset(~(g.tile_id == 12) | (np.cumsum(g.tile_id == 12) <= 12))
    sel = g.tile_id == 12
    noise = np.random.default_rng(2).normal(scale=15.0, size=(12, 2))
    mov = g.mov_xy.copy()
    mov[sel] += noise - np.median(noise, axis=0) + [5.0, 0.0]
    out = neighbour_disagreement(GCPSet(g.ref_xy, mov, g.confidence, g.sigma2, g.tile_id))
    row = out["tiles"][12]
    assert row["n"] == 12 and 4.0 < row["deviation_px"] < 7.0
    assert row["limit_px"] > row["deviation_px"] and 12 not in out["disagreeing"], row
    # the same offset in 60 matches scattered by 0.3 px disagrees
    assert neighbour_disagreement(_scene(displaced={12: (5.0, 0.0)}))["disagreeing"] == [12]


# ------------------------------------------------------------------------------------------------
# the engine: a UFM tile whose matches are displaced is searched again at pair level
# ------------------------------------------------------------------------------------------------

TRUE = np.array([2.0, -1.0])  # the scene's displacement (work px)


def _tile_result(tid, tile, disp, n=40, seed=0):
    from ufm_coreg.execute.tasks import TileResult

    rng = np.random.default_rng(seed + tid)
    k1 = rng.uniform(0, tile, (n, 2))
    k0 = k1 + np.asarray(disp) + rng.normal(scale=0.2, size=(n, 2))
    return TileResult(tid, "matched", 0.95, k0, k1, np.full(n, 0.9), np.full(n, 0.5))


def _stage7(monkeypatch, displaced, fixed, matcher="ufm", n_side=4, tile=256, found=None):
    """Stage 7 on a 4x4-tile state whose tiles found ``TRUE`` but ``displaced`` (tile id -> displacement);
    the pair-level search (stubbed) finds ``TRUE`` in 200 matches on the tiles in ``fixed``, the
    displacement ``found`` gives a tile, and the same displaced matches elsewhere. Returns the state and
    the tiles searched, in order."""
    from types import SimpleNamespace

    from ufm_coreg.engine import match
    from ufm_coreg.engine.state import RunState, Timer, make_config
    from ufm_coreg.geo.tiling import Tile
    from ufm_coreg.matching import pair_search
    from ufm_coreg.progress import NullReporter

    s = RunState(make_config(None, {}), NullReporter(), Timer(), "m.tif", "r.tif")
    s.matcher_name, s.spec = matcher, SimpleNamespace(instance=None)
    s.selected = [Tile(i, (i % n_side) * tile, (i // n_side) * tile, tile, tile) for i in range(n_side * n_side)]
    s.tasks = [SimpleNamespace(tile=t, min_valid=0.5, screened=False) for t in s.selected]
    s.results = {t.id: _tile_result(t.id, tile, displaced.get(t.id, TRUE)) for t in s.selected}
    searched = []

    def research(task, spec):
        tid = task.tile.id
        searched.append(tid)
        disp = TRUE if tid in fixed else (found or {}).get(tid, displaced.get(tid, TRUE))
        return _tile_result(tid, tile, disp, n=200, seed=100)

    monkeypatch.setattr(pair_search, "research_tile", research)
    match.search_pairs(s)
    return s, searched


def test_stage7_searches_the_disagreeing_tile_and_keeps_what_agrees(monkeypatch):
    s, searched = _stage7(monkeypatch, {5: TRUE + (12.0, -7.0)}, fixed={5})
    assert searched == [5]
    (e,) = s.pair_searched
    assert e["tile_id"] == 5 and e["why"] == "disagrees with neighbours" and e["kept"] is True
    assert (e["n_before"], e["n_after"]) == (40, 200) and e["deviation_px"] == pytest.approx(13.9, abs=0.3)
    assert e["limit_px"] == TILE_DISAGREEMENT_MIN_PX and e["deviation_after_px"] < 0.2
    assert s.results[5].n_matches == 200 and "pair search" in s.timer.t
    # the search finds the same wrong place again: the tile keeps its first result
    s, searched = _stage7(monkeypatch, {5: TRUE + (12.0, -7.0)}, fixed=set())
    assert searched == [5] and s.pair_searched[0]["kept"] is False and s.results[5].n_matches == 40
    assert s.pair_searched[0]["deviation_after_px"] == pytest.approx(13.9, abs=0.3)
    # closer by more than the limit, with more matches: kept; closer by less: not
    for closer, kept in ((5.0, True), (2.0, False)):
        wrong = TRUE + (12.0, -7.0)
        s, _ = _stage7(monkeypatch, {5: wrong}, fixed=set(), found={5: wrong - closer * np.array([12.0, -7.0]) / 13.89})
        assert s.pair_searched[0]["kept"] is kept, (closer, s.pair_searched[0])


def test_stage7_searches_at_most_four_disagreeing_tiles_the_worst_first(monkeypatch):
    from ufm_coreg.engine.match import MAX_DISAGREEING_TILES

    # five tiles of 5x5, 5 to 17 px off in different directions
    off = {t: TRUE + m * np.array([np.cos(a), np.sin(a)])
           for t, m, a in ((0, 5.0, 0.0), (4, 8.0, 2.0), (12, 11.0, 4.0), (20, 14.0, 1.0), (24, 17.0, 3.0))}
    s, searched = _stage7(monkeypatch, off, fixed=set(off), n_side=5)
    assert MAX_DISAGREEING_TILES == 4 and searched == [24, 20, 12, 4]
    assert [e["kept"] for e in s.pair_searched] == [True] * 4 and s.results[0].n_matches == 40


def test_stage7_leaves_agreeing_tiles_and_other_matchers_alone(monkeypatch):
    s, searched = _stage7(monkeypatch, {}, fixed=set())
    assert searched == [] and s.pair_searched == [] and "pair search" not in s.timer.t
    s, searched = _stage7(monkeypatch, {5: TRUE + (12.0, -7.0)}, fixed={5}, matcher="classical")
    assert searched == [] and s.pair_searched == []


def test_stage7_a_tile_that_found_too_little_is_searched_once(monkeypatch):
    """A tile with few matches is searched for that reason ("few matches"); the tiles that disagree after
    it are searched besides."""
    from ufm_coreg.execute.tasks import TileResult

    s, searched = _stage7(monkeypatch, {5: TRUE + (12.0, -7.0)}, fixed={5, 10})
    assert [e["why"] for e in s.pair_searched] == ["disagrees with neighbours"]

    def few_at_10(s_results):
        s_results[10] = TileResult(10, "matched", 0.95, np.zeros((3, 2)), np.zeros((3, 2)), np.ones(3))

    from ufm_coreg.engine import match

    first = match.search_pairs

    def with_few(state):
        few_at_10(state.results)
        first(state)

    monkeypatch.setattr(match, "search_pairs", with_few)
    s, searched = _stage7(monkeypatch, {5: TRUE + (12.0, -7.0)}, fixed={5, 10})
    assert searched == [10, 5]
    assert [(e["tile_id"], e["why"], e["kept"]) for e in s.pair_searched] == [
        (10, "few matches", True), (5, "disagrees with neighbours", True)]


TILE = 256
WRONG = (11.0, -7.0)  # added to one tile's moving keypoints after the tiles' own search


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from ufm_coreg.demo import make_demo_pair

    return make_demo_pair(tmp_path_factory.mktemp("disagree"), size=3 * TILE)


def _run(scene, tmp_path, monkeypatch, matcher, wrong_tile):
    """coregister ``scene`` in 3x3 tiles with ``matcher``; the first search's matches of ``wrong_tile``
    (None: none) displaced by ``WRONG``, as a matcher locked onto the wrong place leaves them."""
    from dataclasses import replace

    from ufm_coreg.api import coregister
    from ufm_coreg.engine import match

    first = match.match_tiles

    def displaced(s):
        first(s)
        if wrong_tile is not None:
            r = s.results[wrong_tile]
            s.results[wrong_tile] = replace(r, keypoints0=r.keypoints0 + np.asarray(WRONG))

    monkeypatch.setattr(match, "match_tiles", displaced)
    return coregister(scene.moving, scene.reference, tmp_path / "out.tif", matcher=matcher, tile_size=TILE,
                      cloud_screen=False, matcher_options={"threads": 1} if matcher == "ufm" else None)


@pytest.mark.slow  # UFM on nine 256-px tiles and one pair-level search, on the CPU
def test_a_ufm_tile_that_disagrees_is_searched_again_and_rescued(scene, tmp_path, monkeypatch):
    import json

    from ufm_coreg.demo import check_point_errors
    from ufm_coreg.model.weights import default_weights_available

    if not default_weights_available():
        pytest.skip("UFM's default weights are not installed")
    res = _run(scene, tmp_path, monkeypatch, "ufm", wrong_tile=4)
    rep = json.loads((tmp_path / "out.report.json").read_text())
    entries = rep["pair_search"]
    # the displaced tile, and no other, was searched because it disagrees with its neighbours
    assert [(e["tile_id"], e["why"]) for e in entries] == [(4, "disagrees with neighbours")], entries
    e = entries[0]
    assert e["deviation_px"] == pytest.approx(np.hypot(*WRONG), abs=1.0), e
    assert e["limit_px"] >= TILE_DISAGREEMENT_MIN_PX and e["deviation_after_px"] < 1.0 and e["kept"] is True, e
    assert e["n_before"] > 0 and e["n_after"] > 0 and e["chosen"] in ("matcher", "structural", "none"), e
    # the tile's kept matches are the re-searched ones: it contributes GCPs to the fit again
    row = next(t for t in rep["tiles"]["items"] if t["id"] == 4)
    assert row["n_matches"] == e["n_after"] and row["n_kept"] > 0, row
    assert res.status == "aligned" and check_point_errors(scene, res.transform)["rmse_px"] < 0.3
    assert "pair search" in rep["timings"]


@pytest.mark.slow  # UFM on nine 256-px tiles, on the CPU
def test_tiles_that_agree_are_not_searched_again(scene, tmp_path, monkeypatch):
    from ufm_coreg.model.weights import default_weights_available

    if not default_weights_available():
        pytest.skip("UFM's default weights are not installed")
    res = _run(scene, tmp_path, monkeypatch, "ufm", wrong_tile=None)
    assert res.report["pair_search"] is None and "pair search" not in res.report["timings"]


@pytest.mark.slow  # the classical matcher on nine 256-px tiles: 4.4 s measured (14 s under load)
def test_classical_tiles_are_not_searched_again(scene, tmp_path, monkeypatch):
    """The classical matcher's tiles run as its pairs do: a disagreeing tile is left to the filters."""
    res = _run(scene, tmp_path, monkeypatch, "classical", wrong_tile=4)
    assert res.report["pair_search"] is None
    assert res.status == "aligned"
