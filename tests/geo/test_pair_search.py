"""The pair-level search for small scenes (ufm_coreg.matching.pair_search) and the region hold-out that
a TPS or poly3 of ``--transform auto`` must pass (ufm_coreg.geo.filtering.region_holdout)."""
from __future__ import annotations

import numpy as np
import pytest

from ufm_coreg.demo import texture


def _pair(shift, size=120, seed=4):
    """A 120-px terrain texture (reference) and the same content displaced by ``shift`` px (moving:
    the content at reference px p appears at p + shift), with speckle-like multiplicative noise."""
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    ref = texture(xs * 10.0, ys * 10.0, seed)
    mov = texture((xs - shift[0]) * 10.0, (ys - shift[1]) * 10.0, seed)
    rng = np.random.default_rng(1)
    mov = mov * rng.gamma(40.0, 1.0 / 40.0, mov.shape)
    return mov.astype(np.float32), ref.astype(np.float32)


class _Sparse:
    """A stand-in for a pair-level matcher that finds only a few matches (as UFM does on a 120-px
    Sentinel-1 patch): five correspondences at the true shift."""

    name = "sparse"

    def __init__(self, shift):
        self.shift = np.asarray(shift, float)

    def match(self, image0, image1, modalities=("optical", "optical"), mask0=None, mask1=None):
        from ufm_coreg.matching.base import MatchResult

        k1 = np.array([[30.0, 30.0], [90.0, 30.0], [60.0, 60.0], [30.0, 90.0], [90.0, 90.0]])
        return MatchResult(k1 + self.shift, k1, np.full(5, 0.9), None, {})


def test_pair_search_turns_a_few_matches_into_many_at_the_true_shift():
    from ufm_coreg.matching.pair_search import pair_search

    d = np.array([3.4, -2.2])
    mov, ref = _pair(d)
    ok = np.ones(mov.shape, bool)
    res = pair_search(_Sparse(d), mov, ok, ref, ok, ("optical", "optical"))
    info = res.extras["pair_search"]
    assert info["n_matcher"] == 5 and info["chosen"] in ("matcher", "structural"), info
    good = res.confidence >= 0.2
    assert good.sum() >= 30, (good.sum(), info)
    disp = res.keypoints0[good] - res.keypoints1[good]
    np.testing.assert_allclose(np.median(disp, axis=0), d, atol=0.15)
    assert res.extras["support_px"] == 48


def test_pair_search_without_matcher_matches_still_finds_a_small_shift():
    """The candidate "none" (the georeferencing as it is) and the structural vote carry a pair whose
    matcher found nothing."""
    from ufm_coreg.matching.base import MatchResult
    from ufm_coreg.matching.pair_search import pair_search

    class _Nothing:
        def match(self, *a, **k):
            return MatchResult.empty()

    d = np.array([-1.3, 2.6])
    mov, ref = _pair(d, seed=7)
    ok = np.ones(mov.shape, bool)
    res = pair_search(_Nothing(), mov, ok, ref, ok, ("optical", "optical"))
    good = res.confidence >= 0.2
    assert good.sum() >= 30
    np.testing.assert_allclose(np.median(res.keypoints0[good] - res.keypoints1[good], axis=0), d, atol=0.15)


def test_needs_pair_search_is_for_matched_tiles_with_few_matches():
    from ufm_coreg.execute.tasks import TileResult
    from ufm_coreg.matching.pair_search import MIN_TILE_MATCHES, needs_pair_search

    few = TileResult(0, "matched", 0.9, np.zeros((3, 2)), np.zeros((3, 2)), np.ones(3))
    many = TileResult(1, "matched", 0.9, np.zeros((MIN_TILE_MATCHES, 2)), np.zeros((MIN_TILE_MATCHES, 2)),
                      np.ones(MIN_TILE_MATCHES))
    assert needs_pair_search(few, 0.5) and not needs_pair_search(many, 0.5)
    assert not needs_pair_search(TileResult(2, "skipped: 10% valid", 0.1), 0.5)
    assert needs_pair_search(TileResult(3, "failed: boom", 0.9), 0.5)


def test_region_holdout_rejects_a_model_that_only_interpolates_neighbours():
    """GCPs whose errors are correlated over ~40 px (as overlapping templates' are) on a pure shift: a
    TPS interpolates them and wins the neighbourhood CV, but predicting whole quarters of the scene
    it does no better than the shift; a real smooth warp is predicted better by the TPS."""
    from ufm_coreg.geo.filtering import region_holdout

    rng = np.random.default_rng(3)
    ref = rng.uniform(0, 400, (300, 2))
    # a smooth random field of ~1 px: correlated noise, no warp
    k = rng.normal(size=(6, 2)) / 60.0
    ph = rng.uniform(0, 2 * np.pi, 6)
    noise = np.stack([np.cos(ref @ k.T + ph).sum(1), np.sin(ref @ k.T + ph).sum(1)], 1) * 0.4
    mov = ref + np.array([2.0, -1.0]) + noise
    w = np.ones(len(ref))
    rr = region_holdout(["tps", "shift", "affine"], ref, mov, w, buffer_px=10.0)
    assert rr["tps"] is not None and rr["tps"] > 0.9 * min(rr["shift"], rr["affine"]), rr
    # a genuine second-order warp of ~3 px plus small independent noise
    u = (ref - 200.0) / 200.0
    warp = np.stack([1.5 * u[:, 0] ** 2 + 0.8 * u[:, 0] * u[:, 1], 1.2 * u[:, 1] ** 2 - 1.0 * u[:, 0] ** 2], 1)
    mov2 = ref + warp + rng.normal(scale=0.1, size=ref.shape)
    rr2 = region_holdout(["poly3", "shift", "affine"], ref, mov2, w, buffer_px=10.0)
    assert rr2["poly3"] < 0.5 * min(rr2["shift"], rr2["affine"]), rr2


@pytest.mark.parametrize("kind", ["tps"])
def test_auto_choice_drops_an_unconfirmed_tps(kind):
    """engine.fit.confirm_by_regions: a TPS chosen by the neighbourhood CV on correlated noise is replaced by
    a simpler kind, and the report says why."""
    from ufm_coreg.engine.fit import confirm_by_regions as _confirm_by_regions
    from ufm_coreg.geo.gcps import GCPSet
    from ufm_coreg.geo.transforms import fit_transform

    rng = np.random.default_rng(5)
    ref = rng.uniform(0, 400, (300, 2))
    k = rng.normal(size=(6, 2)) / 60.0
    ph = rng.uniform(0, 2 * np.pi, 6)
    noise = np.stack([np.cos(ref @ k.T + ph).sum(1), np.sin(ref @ k.T + ph).sum(1)], 1) * 0.4
    mov = ref + np.array([2.0, -1.0]) + noise
    g = GCPSet(ref, mov, np.ones(len(ref)), np.full(len(ref), 0.01), np.zeros(len(ref), int))
    T = fit_transform(kind, ref, mov, g.weights())
    rep = {"chosen": kind, "reason": "tps lowers the CV", "cv_rmse_px": {"shift": 0.6, "affine": 0.6, kind: 0.3}}
    T2, rep2 = _confirm_by_regions(T, rep, g, g.weights(), ("shift", "affine", "poly2", "poly3", "tps"), 10.0)
    assert T2.kind in ("shift", "affine", "poly2"), rep2
    assert rep2["region_check"][0]["kind"] == kind and not rep2["region_check"][0]["confirmed"]
    assert "not confirmed by GCPs in other parts of the scene" in rep2["reason"]
