"""Staged GCP filtering: outliers go, smooth distortions stay, every stage is reported."""
from __future__ import annotations

import numpy as np
import pytest

from ufm_coreg.errors import ConfigError
from ufm_coreg.geo.filtering import FilterConfig, filter_gcps, reject_by_model
from ufm_coreg.geo.gcps import GCPSet
from ufm_coreg.geo.transforms import fit_transform, rmse
from ufm_coreg.matching.base import MatchResult


def _field(w, amp):
    def truth(p):
        u = (p - w / 2) / (w / 2)
        return p + np.column_stack(
            [2.0 + amp * u[:, 0] ** 2 - 0.5 * amp * u[:, 0] * u[:, 1], -1.0 + amp * u[:, 1] ** 2 + 0.4 * amp * u[:, 0]]
        )
    return truth


def _grid_gcps(w, step, tile, truth, noise=0.1, seed=0):
    rng = np.random.default_rng(seed)
    xs = np.arange(step, w - step, step, dtype=float)
    gx, gy = np.meshgrid(xs, xs)
    ref = np.column_stack([gx.ravel(), gy.ravel()])
    tid = (ref[:, 1] // tile) * 1000 + ref[:, 0] // tile
    mov = truth(ref) + rng.normal(0, noise, ref.shape)
    n = len(ref)
    return GCPSet(ref, mov, rng.uniform(0.4, 1.0, n), np.full(n, 0.01), tid.astype(int))


def _kept_mask(original: GCPSet, kept: GCPSet) -> np.ndarray:
    keys = {tuple(r) for r in kept.ref_xy}
    return np.array([tuple(r) in keys for r in original.ref_xy])


@pytest.mark.parametrize("w,amp", [(627, 4.0), (2048, 4.0), (2048, 8.0)])
def test_smooth_distortion_survives_every_stage(w, amp):
    g = _grid_gcps(w, 32, 512, _field(w, amp))
    kept, info = filter_gcps(g)
    assert len(kept) == len(g), info["stages"]
    names = [s["name"] for s in info["stages"]]
    assert names == ["finite", "confidence", "tile consistency", "global model", "neighbour consistency", "thinning"]
    for s in info["stages"]:
        assert s["in"] >= s["out"] and s["n_in"] == s["in"]
    assert info["n_in"] == len(g) and info["n_out"] == len(kept)


def test_random_and_clustered_outliers_are_removed():
    w = 2048
    truth = _field(w, 4.0)
    g = _grid_gcps(w, 32, 512, truth)
    rng = np.random.default_rng(1)
    n = len(g)
    bad = rng.random(n) < 0.2
    g.mov_xy[bad] += rng.uniform(-15, 15, (bad.sum(), 2))
    bad &= np.hypot(*(g.mov_xy - truth(g.ref_xy)).T) > 1.0  # a "random" error under 1 px is not an outlier
    whole_tile = g.tile_id == g.tile_id[n // 2]  # one tile matched a coherent wrong offset
    g.mov_xy[whole_tile] = truth(g.ref_xy[whole_tile]) + np.array([7.0, 4.0])
    bad |= whole_tile
    kept, info = filter_gcps(g)
    keep = _kept_mask(g, kept)
    assert not (keep & bad).any(), f"{int((keep & bad).sum())} outliers kept"
    assert (keep & ~bad).sum() >= 0.95 * (~bad).sum()
    T = fit_transform("poly2", kept.ref_xy, kept.mov_xy, kept.weights())
    q = np.random.default_rng(2).uniform(64, w - 64, (1000, 2))
    assert rmse(T(q) - truth(q)) < 0.02
    gm = next(s for s in info["stages"] if s["name"] == "global model")
    assert gm["magsac_inliers"] <= gm["in"] and gm["out"] >= gm["magsac_inliers"]


def test_confidence_sigma2_and_finite_stages():
    g = _grid_gcps(640, 32, 640, lambda p: p + 1.0)
    n = len(g)
    g.confidence[:10] = 0.05
    g.sigma2[10:15] = 9.0
    g.mov_xy[15] = np.nan
    kept, info = filter_gcps(g, FilterConfig(min_confidence=0.2, max_sigma2=4.0))
    st = {s["name"]: s for s in info["stages"]}
    assert st["finite"]["out"] == n - 1
    assert st["confidence"]["in"] == n - 1 and st["confidence"]["out"] == n - 16
    assert len(kept) == n - 16
    assert (kept.confidence >= 0.2).all() and (kept.sigma2 <= 4.0).all()


def test_thinning_keeps_the_best_per_cell_and_removes_duplicates():
    ref = np.array([[5.0, 5.0], [6.0, 6.0], [7.0, 5.0], [40.0, 5.0], [41.0, 6.0]])
    conf = np.array([0.5, 0.9, 0.9, 0.3, 0.8])
    sig = np.array([0.1, 0.1, 0.05, 0.1, 0.1])
    g = GCPSet(ref, ref + 1.0, conf, sig, np.zeros(5, int))
    cfg = FilterConfig(tile_mad_k=0, ransac_threshold_px=0, local_k=0, thin_cell_px=32, max_per_cell=1)
    kept, info = filter_gcps(g, cfg)
    assert sorted(map(tuple, kept.ref_xy)) == [(7.0, 5.0), (41.0, 6.0)]  # best conf/sigma2 per cell
    kept2, _ = filter_gcps(g, FilterConfig(tile_mad_k=0, ransac_threshold_px=0, local_k=0, max_per_cell=2))
    assert len(kept2) == 4
    # duplicates from overlapping tiles collapse to one point
    d = GCPSet.concat([g, g])
    assert len(filter_gcps(d, cfg)[0]) == 2
    assert [s["name"] for s in info["stages"]] == ["finite", "confidence", "thinning"]


def test_reject_by_model():
    rng = np.random.default_rng(3)
    ref = rng.uniform(0, 1000, (200, 2))
    mov = ref + np.array([2.0, -1.0]) + rng.normal(0, 0.1, ref.shape)
    mov[:5] += 3.0
    g = GCPSet(ref, mov)
    T = fit_transform("shift", ref, mov)
    kept, info = reject_by_model(T, g, k=3.0)
    assert info["in"] == 200 and info["out"] == len(kept)
    assert not _kept_mask(g, kept)[:5].any()
    assert len(kept) >= 193
    assert 0.05 < info["sigma_px"] < 0.2 and info["threshold_px"] > 0.1
    empty, inf0 = reject_by_model(T, GCPSet.empty())
    assert len(empty) == 0 and inf0["out"] == 0


def test_config_validation_and_dict_config_and_empty():
    with pytest.raises(ConfigError, match="min_confidence"):
        FilterConfig(min_confidence=-1)
    with pytest.raises(ConfigError, match="neighbours"):
        FilterConfig(neighbours=0)
    with pytest.raises(TypeError):
        FilterConfig(unknown_key=1)
    kept, info = filter_gcps(GCPSet.empty(), {"min_confidence": 0.3})
    assert len(kept) == 0 and info["config"]["min_confidence"] == 0.3


def test_deterministic_and_from_match_offsets():
    g = _grid_gcps(1024, 32, 512, _field(1024, 4.0))
    g.mov_xy[::17] += 9.0
    a, ia = filter_gcps(g)
    b, ib = filter_gcps(g)
    assert np.array_equal(a.ref_xy, b.ref_xy) and ia["stages"] == ib["stages"]
    # tile px -> work px: keypoints1 (reference) + tile offset, keypoints0 (moving) likewise
    r = MatchResult([[10.0, 20.0]], [[9.0, 19.5]], [0.7], None)
    s = GCPSet.from_match(r, tile_offset_xy=(100, 200), tile_id=4)
    assert np.allclose(s.ref_xy, [[109.0, 219.5]]) and np.allclose(s.mov_xy, [[110.0, 220.0]])
    assert s.tile_id[0] == 4 and s.sigma2[0] == 0.25
