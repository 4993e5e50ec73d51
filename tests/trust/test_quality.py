"""The verdict's evidence on synthetic GCP sets with a known truth: duplicates, held-out residuals,
coverage, significance / "already aligned", image similarity, per-GCP sigma, the tile map."""
from __future__ import annotations

import json

import numpy as np
import pytest
from ufm_coreg.errors import ConfigError
from ufm_coreg.geo.gcps import GCPSet
from ufm_coreg.geo import quality
from ufm_coreg.geo.quality import (QualityConfig, content_check, coverage_evidence, cross_validate, gcp_sigma,
                                   image_similarity, independent_gcps, significance, similarity_change,
                                   systematic_floor, tile_map, write_tile_map)
from ufm_coreg.geo.reasons import CODES, data_fields
from ufm_coreg.geo.similarity import warp_peak
from ufm_coreg.geo.transforms import ShiftTransform, fit_transform

VALID = np.ones((64, 64), bool)  # a 512² overlap on a coarse grid of 8 px cells
FACTOR = 8.0


def codes(messages) -> list[str]:
    return [m.code for m in messages]


def assess(gcps, T, config=None, **kw):
    """:func:`ufm_coreg.geo.quality.assess`, checking that every reason, warning and suggestion it
    gives carries a code of its own from CODES with the data fields its entry lists
    (``prior_warnings`` are the caller's)."""
    v = quality.assess(gcps, T, config, **kw)
    own = v.warnings[len(kw.get("prior_warnings", ())):]
    for m in list(v.reasons) + own + quality.suggest(v, {}):
        assert getattr(m, "code", "other") in CODES and m.code != "other", m
        assert set(m.data) == set(data_fields(m.code)), (m.code, m.data)
        for part in m.data.get("because", []):
            assert set(part) - {"code"} == set(data_fields(part["code"])), part
    if v.status == "refused":
        assert v.to_dict()["reason_codes"][0]["code"] == v.reasons[0].code
    return v


def lattice_gcps(shift=(0.0, 0.0), noise=0.05, n_side=12, seed=0, size=512, sigma2=None):
    rng = np.random.default_rng(seed)
    g = np.linspace(20, size - 20, n_side)
    ref = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    mov = ref + np.asarray(shift) + rng.normal(0, noise, ref.shape)
    n = len(ref)
    s2 = np.full(n, noise ** 2 if sigma2 is None else sigma2)
    tiles = (ref[:, 0] >= size / 2).astype(int) + 2 * (ref[:, 1] >= size / 2).astype(int)
    return GCPSet(ref, mov, np.full(n, 0.8), s2, tiles)


def test_duplicates_from_overlapping_tiles_count_once():
    base = lattice_gcps(n_side=3)
    feature = np.array([[60.0, 60.0]])
    dup = GCPSet(np.repeat(feature, 3, 0) + [[0, 0], [0.4, 0.1], [0.2, -0.5]], np.repeat(feature + 2.7, 3, 0),
                 np.array([0.5, 0.9, 0.7]), np.full(3, 0.01), np.array([4, 5, 6]))
    both = GCPSet.concat([base, dup])
    ind, info = independent_gcps(both, 1.0)
    assert len(both) == 12 and len(ind) == 10 and info["n_clusters_merged"] == 1
    kept = ind.tile_id[np.isin(ind.tile_id, [4, 5, 6])]
    assert kept.tolist() == [5]  # the highest-weight copy
    # the 120-px BigEarthNet case: one feature three times is one GCP, and that refuses
    v = assess(*_single(dup), valid=np.ones((15, 15), bool), factor=8.0)
    assert v.status == "refused" and v.reasons[0].code == "few_independent_gcps"
    assert v.reasons[0].data == {"n": 1, "merged": 0, "minimum": 6}


def test_a_code_carries_the_message_users_see():
    """The code is for scripts and front ends; the message (the string itself) is what the CLI, the
    report's ``reasons`` and the log print; both reach the report, and pickling keeps both."""
    import pickle

    g = lattice_gcps(n_side=2)
    v = assess(g, ShiftTransform(np.zeros(2)), QualityConfig(), valid=VALID, factor=FACTOR, dedup={"n_in": 7})
    r = v.reasons[0]
    assert r == "only 4 independent GCPs (after merging 3 duplicates), fewer than the 6 required"
    assert (r.code, r.data) == ("few_independent_gcps", {"n": 4, "merged": 3, "minimum": 6})
    d = json.loads(json.dumps(v.to_dict(), default=float))
    assert d["reasons"][0] == str(r) and d["reason_codes"][0] == {"code": "few_independent_gcps", "n": 4,
                                                                  "merged": 3, "minimum": 6}
    assert d["warning_codes"] == [] == v.warnings
    back = pickle.loads(pickle.dumps(r))
    assert (back, back.code, back.data) == (r, r.code, r.data)
    plain = quality.Verdict("refused", ["a message from elsewhere"]).to_dict()
    assert plain["reason_codes"] == [{"code": "other"}]


def _single(dup):
    ind, info = independent_gcps(dup, 1.0)
    return ind, ShiftTransform(np.array([2.7, 2.7])), QualityConfig()


def test_block_cross_validation_exposes_a_local_cluster_that_a_spline_follows():
    g = lattice_gcps(noise=0.05, n_side=16)
    bad = (g.ref_xy[:, 0] > 380) & (g.ref_xy[:, 1] > 380)  # a 3-px wrong cluster (clouds) in one corner
    g.mov_xy[bad] += [3.0, -1.0]
    tps = fit_transform("tps", g.ref_xy, g.mov_xy, g.weights())
    fitted = np.hypot(*(tps(g.ref_xy[bad]) - g.mov_xy[bad]).T)
    cv = cross_validate("tps", g, block_px=128.0)
    held = np.hypot(*cv["residuals"][bad].T)
    assert fitted.mean() < 1.0  # the spline follows the cluster...
    assert np.nanmedian(held) > 2.0  # ...but neighbours predict the cluster's block badly
    clean = cross_validate("shift", lattice_gcps(noise=0.05, n_side=16))
    assert clean["rmse_px"] == pytest.approx(0.05 * np.sqrt(2), rel=0.25)


def test_coverage_hull_and_quadrants():
    g = lattice_gcps()
    full = coverage_evidence(g.ref_xy, VALID, FACTOR)
    assert full["hull_fraction"] == pytest.approx((472 / 512) ** 2, abs=0.02) and not full["empty_quadrants"]
    corner = g.subset((g.ref_xy[:, 0] < 200) & (g.ref_xy[:, 1] < 200))
    c = coverage_evidence(corner.ref_xy, VALID, FACTOR)
    assert c["hull_fraction"] < 0.15 and sorted(c["empty_quadrants"]) == ["ne", "se", "sw"]
    assert c["quadrants"]["nw"] == len(corner)


def test_significance_tells_noise_from_a_real_shift():
    zero = lattice_gcps(shift=(0.0, 0.0), noise=0.3, seed=2)
    T0 = fit_transform("shift", zero.ref_xy, zero.mov_xy, zero.weights())
    s0 = significance(T0, zero, VALID, FACTOR)
    assert s0["p_value"] > 0.001 and s0["z_rms"] < 3.0 and s0["z_mean"] < 3.0 and s0["correction_rms_px"] < 0.1
    real = lattice_gcps(shift=(0.5, 0.0), noise=0.05, seed=2)
    T1 = fit_transform("shift", real.ref_xy, real.mov_xy, real.weights())
    s1 = significance(T1, real, VALID, FACTOR)
    assert s1["p_value"] < 1e-10 and s1["z_rms"] > 20 and s1["correction_rms_px"] == pytest.approx(0.5, abs=0.02)
    # a shift's standard error: 0.05 px per axis over 144 GCPs -> about 0.05·√2/12 = 0.006 px
    assert 0.003 < s1["se_rms_px"] < 0.02 and s1["se_sandwich_rms_px"] == pytest.approx(0.0059, rel=0.3)


def test_null_corrections_stay_within_three_standard_errors():
    """Pure noise (independent, 0.3 px): the fitted correction of every kind is estimation noise,
    z_rms ≈ 1 (the largest pointwise ratio, z_max, is often ≥ 3 for the polynomials)."""
    rng = np.random.default_rng(11)
    for kind in ("shift", "affine", "poly2", "poly3"):
        zs = []
        for _ in range(8):
            ref = rng.uniform(10, 500, (150, 2))
            mov = ref + rng.normal(0, 0.3, ref.shape)
            g = GCPSet(ref, mov, np.full(150, 0.8), np.full(150, 0.09), np.zeros(150, int))
            s = significance(fit_transform(kind, g.ref_xy, g.mov_xy, g.weights()), g, VALID, FACTOR)
            zs.append(max(s["z_rms"], s["z_mean"]))
        assert max(zs) < 3.0 and 0.3 < np.median(zs) < 2.0, (kind, zs)


def haze_strips(seed=0, shift=(0.0, 0.0)):
    """The Landsat-8 B2 -> B3 geometry: a dense strip of clear ground (aligned to 0.07 px) and a strip
    of thin haze whose parallax moves the content by up to 1.2 px along one direction, coherently over
    ~200 px (low confidence), the middle of the overlap masked (clouds)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(16, 512, 32.0)
    top = np.stack(np.meshgrid(xs, [24.0, 56.0]), -1).reshape(-1, 2)
    bot = np.stack(np.meshgrid(xs, [360.0, 392.0, 424.0, 456.0, 488.0]), -1).reshape(-1, 2)
    ref = np.concatenate([top, bot])
    amp = 1.2 * np.sin(2 * np.pi * top[:, 0] / 380.0 + 0.7)
    d_top = amp[:, None] * np.array([-0.38, 0.92]) + rng.normal(0, 0.08, top.shape)
    d_bot = rng.normal(0, 0.015, bot.shape) + [0.03, 0.06]
    mov = ref + np.concatenate([d_top, d_bot]) + np.asarray(shift, float)
    conf = np.concatenate([np.full(len(top), 0.4), np.full(len(bot), 0.9)])
    s2 = np.concatenate([np.full(len(top), 0.015), np.full(len(bot), 0.003)])
    return GCPSet(ref, mov, conf, s2, (ref[:, 1] > 256).astype(int))


def test_a_poly3_that_follows_regional_apparent_motion_is_not_applied():
    """The fixed floor off (min_correction_px = 0): only the measured uncertainty decides. The poly3
    follows the haze strip (0.35 px RMS, F test p < 1e-20, 3 pointwise standard errors somewhere:
    a pointwise rule would apply it); against its block-bootstrap standard error it is noise -> already
    aligned. A real (2, -1) px shift on top is measured (its mean) and applied."""
    cfg = QualityConfig(min_correction_px=0.0)
    g = haze_strips()
    T = fit_transform("poly3", g.ref_xy, g.mov_xy, g.weights())
    v = assess(g, T, cfg, valid=VALID, factor=FACTOR)
    s, h = v.evidence["significance"], v.evidence["do_no_harm"]
    assert s["correction_rms_px"] > 0.3 and s["p_value"] < 1e-20 and s["z_max"] >= 3.0  # a pointwise rule: apply
    assert s["z_rms"] < 1.5 and s["z_mean"] < 1.5
    assert v.status == "aligned" and v.already_aligned and v.applied == "identity"
    assert h["decided_by"] == "uncertainty" and h["measured"] is False and h["min_correction_px"] == 0.0
    assert v.reasons[0].code == "already_aligned" and v.reasons[0].data["decided_by"] == "uncertainty"
    because = {b["code"]: b for b in v.reasons[0].data["because"]}
    assert because["correction_not_measured"]["z_rms"] == pytest.approx(s["z_rms"])
    assert because["correction_not_measured"]["significance_z"] == 3.0 and "correction_below_minimum" not in because
    moved = haze_strips(shift=(2.0, -1.0))
    Tm = fit_transform("poly3", moved.ref_xy, moved.mov_xy, moved.weights())
    vm = assess(moved, Tm, cfg, valid=VALID, factor=FACTOR)
    hm = vm.evidence["do_no_harm"]
    assert not vm.already_aligned and vm.applied == "fitted" and hm["measured"] and hm["z_mean"] > 5
    assert hm["decided_by"] is None


def test_verdict_aligned_already_aligned_and_refusals():
    cfg = QualityConfig()
    # a clear 2 px shift: aligned, the fit is applied
    g = lattice_gcps(shift=(2.0, -1.0), noise=0.05)
    T = fit_transform("shift", g.ref_xy, g.mov_xy, g.weights())
    v = assess(g, T, cfg, valid=VALID, factor=FACTOR, n_raw=len(g))
    assert v.status == "aligned" and v.applied == "fitted" and not v.already_aligned and not v.warnings
    assert v.evidence["cross_validation"]["rmse_px"] < 0.15
    # nothing to correct: already aligned, the identity is applied
    z = lattice_gcps(shift=(0.0, 0.0), noise=0.2, seed=4)
    Tz = fit_transform("affine", z.ref_xy, z.mov_xy, z.weights())
    vz = assess(z, Tz, cfg, valid=VALID, factor=FACTOR, n_raw=len(z))
    assert vz.status == "aligned" and vz.already_aligned and vz.applied == "identity"
    assert codes(vz.reasons) == ["already_aligned"]
    # a significant but tiny correction stays below the systematic floor of optical bands (0.35 px)
    t = lattice_gcps(shift=(0.2, 0.1), noise=0.02, seed=5)
    Tt = fit_transform("shift", t.ref_xy, t.mov_xy, t.weights())
    vt = assess(t, Tt, cfg, valid=VALID, factor=FACTOR, modalities=("optical", "nir"))
    assert vt.evidence["significance"]["p_value"] < 1e-6 and vt.already_aligned
    assert codes(vt.reasons) == ["already_aligned"] and vt.reasons[0].data["decided_by"] == "min_correction"
    assert vt.reasons[0].data["because"] == [{"code": "correction_below_minimum", "minimum_px": 0.35,
                                              "correction_rms_px": vt.evidence["significance"]["correction_rms_px"]}]
    assert vt.evidence["do_no_harm"]["measured"] and vt.evidence["do_no_harm"]["decided_by"] == "min_correction"
    vt0 = assess(t, Tt, QualityConfig(min_correction_px=0.0), valid=VALID, factor=FACTOR)
    assert not vt0.already_aligned and vt0.applied == "fitted"
    # unrelated images: GCPs that agree on nothing
    rng = np.random.default_rng(7)
    u = lattice_gcps(noise=0.0)
    u.mov_xy += rng.uniform(-3, 3, u.mov_xy.shape)
    Tu = fit_transform("affine", u.ref_xy, u.mov_xy, u.weights())
    vu = assess(u, Tu, cfg, valid=VALID, factor=FACTOR, n_raw=len(u))
    assert vu.status == "refused" and "held_out_misfit" in codes(vu.reasons) and vu.applied == "none"
    misfit = vu.reasons[codes(vu.reasons).index("held_out_misfit")].data
    assert misfit["kind"] == "affine" and misfit["rmse_px"] > misfit["maximum_px"] == 2.0
    # a poor inlier ratio
    vi = assess(g, T, cfg, valid=VALID, factor=FACTOR, n_raw=100 * len(g))
    assert vi.status == "refused" and vi.reasons[0].code == "low_inlier_ratio"
    assert vi.reasons[0].data == {"ratio": 0.01, "n_raw": 100 * len(g), "minimum": 0.05}


def test_warnings_and_strict():
    g = lattice_gcps(shift=(2.0, -1.0), noise=0.05)
    corner = g.subset((g.ref_xy[:, 0] < 150) & (g.ref_xy[:, 1] < 150))
    T = fit_transform("shift", corner.ref_xy, corner.mov_xy, corner.weights())
    v = assess(corner, T, QualityConfig(), valid=VALID, factor=FACTOR, prior_warnings=["3 of 4 tiles failed"])
    assert v.status == "aligned-with-warnings"
    assert v.warnings[0] == "3 of 4 tiles failed" and codes(v.warnings[1:]) == ["partial_coverage"]
    assert v.to_dict()["warning_codes"][0] == {"code": "other"}  # the caller's plain message
    strict = assess(corner, T, QualityConfig(min_quality="aligned"), valid=VALID, factor=FACTOR)
    assert strict.status == "refused" and codes(strict.reasons) == ["warnings_not_accepted"]
    assert strict.reasons[0].data == {"warnings": ["partial_coverage"]}
    assert codes(quality.suggest(strict, {}))[:2] == ["accept_warnings", "widen_coverage"]


def test_a_warp_that_lowers_the_similarity_is_refused():
    g = lattice_gcps(shift=(1.5, 0.0), noise=0.05)
    T = fit_transform("shift", g.ref_xy, g.mov_xy, g.weights())
    worse = [{"kind": "ncc", "before": 0.9, "after": 0.6, "gain": -0.3, "n_px": 1000, "mean_correction_px": 1.5}]
    v = assess(g, T, QualityConfig(), valid=VALID, factor=FACTOR, similarity=worse)
    assert v.status == "refused" and codes(v.reasons) == ["similarity_lowered"]
    assert v.reasons[0].data == {"kind": "ncc", "before": 0.9, "after": 0.6, "mean_correction_px": 1.5}
    better = [{"kind": "ncc", "before": 0.6, "after": 0.9, "gain": 0.3, "n_px": 1000, "mean_correction_px": 1.5}]
    assert assess(g, T, QualityConfig(), valid=VALID, factor=FACTOR, similarity=better).status == "aligned"


def rough_field(size=240, seed=0):
    """Gaussian-smoothed white noise (σ = 2 px): edges in every direction, no long-range order."""
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 2.0) * 1000 + 5000


def test_image_similarity_measures():
    a, b = rough_field(128, 1), rough_field(128, 9)
    valid = np.ones(a.shape, bool)
    assert image_similarity(a, a, valid, "ncc") == pytest.approx(1.0)
    assert image_similarity(a, a.max() - a, valid, "orientation") == pytest.approx(1.0, abs=1e-6)  # inversion
    assert abs(image_similarity(a, b, valid, "orientation")) < 0.1
    assert abs(image_similarity(a, b, valid, "ncc")) < 0.1
    assert image_similarity(a, a, valid, "gradient") == pytest.approx(1.0)


def test_similarity_change_rewards_the_true_shift_and_punishes_a_wrong_one():
    F = rough_field(240, 2)  # F[r, c] = the field at work px (c - 40, r - 40)
    d = (3, -2)
    ref = F[40:200, 40:200]  # work px 0..159
    # moving window: origin (-20, -20), 200 px; it shows F(p - d)
    mov = F[20 - d[1]: 220 - d[1], 20 - d[0]: 220 - d[0]]
    ok, mok = np.ones(ref.shape, bool), np.ones(mov.shape, bool)
    right = similarity_change(mov, mok, (-20, -20), ref, ok, (0, 0), ShiftTransform(np.array(d, float)))
    wrong = similarity_change(mov, mok, (-20, -20), ref, ok, (0, 0), ShiftTransform(-np.array(d, float)))
    assert right["kind"] == "ncc" and right["after"] > 0.99 and right["before"] < 0.5
    assert wrong["gain"] < 0 and wrong["mean_correction_px"] == pytest.approx(np.hypot(*d))
    cross = similarity_change(mov, mok, (-20, -20), 2 * ref.max() - ref, ok, (0, 0),
                              ShiftTransform(np.array(d, float)), modalities=("sar", "optical"))
    assert cross["kind"] == "orientation" and cross["after"] > 0.95 and cross["gain"] > 0.5


def _displaced_pair(d=(3, -2)):
    """A 256² reference tile (work px 0..255) and a 336² moving window (origin (-40, -40)) whose
    content is displaced by ``d``: the true ``T(p) = p + d``."""
    F = rough_field(400, 3)  # F[i, j] = the field at work px (j - 72, i - 72)
    ref = F[72:328, 72:328]
    mov = F[32 - d[1]: 368 - d[1], 32 - d[0]: 368 - d[0]]
    return mov, np.ones(mov.shape, bool), ref, np.ones(ref.shape, bool)


def test_warp_peak_finds_the_offset_that_aligns_the_content():
    d = np.array([3.0, -2.0])
    mov, mok, ref, ok = _displaced_pair(tuple(int(v) for v in d))
    right = warp_peak(mov, mok, (-40, -40), ref, ok, (0, 0), lambda q: q + d, 10)
    assert right["offset_px"] == [0.0, 0.0] and right["at_warp"] > 0.95 and right["peak_z"] > 10
    # T wrong by (+5, +4): the content is aligned by the warp moved by (-5, -4)
    wrong = warp_peak(mov, mok, (-40, -40), ref, ok, (0, 0), lambda q: q + d + [5.0, 4.0], 10)
    assert wrong["offset_px"] == [-5.0, -4.0] and not wrong["on_border"]
    assert wrong["best"] > 0.95 and wrong["at_warp"] < 0.3 and wrong["distance_px"] == pytest.approx(np.hypot(5, 4))
    # beyond the search radius the best offset lies on its border: no located peak
    far = warp_peak(mov, mok, (-40, -40), ref, ok, (0, 0), lambda q: q + d + [9.0, 0.0], 6)
    assert far["on_border"] or far["best"] < 0.5


def test_content_check_refuses_a_warp_that_is_wrong_in_part_of_the_tile():
    """A warp right in the bottom half of the tile and 8 px wrong in the top half (two groups of GCPs
    that an affine bridges, one of them on clouds): the bottom windows agree with it, the top ones
    find the content aligned 8 px away; the similarity gain against the (misaligned) input is positive."""
    d = np.array([3.0, -2.0])
    mov, mok, ref, ok = _displaced_pair((3, -2))

    def T_wrong(q):
        q = np.asarray(q, float)
        return q + d + np.where(q[:, 1:2] < 128, [0.0, 8.0], [0.0, 0.0])

    bad = similarity_change(mov, mok, (-40, -40), ref, ok, (0, 0), T_wrong, search_px=14)
    good = similarity_change(mov, mok, (-40, -40), ref, ok, (0, 0), lambda q: np.asarray(q, float) + d, search_px=14)
    assert len(bad["windows"]) == 4 and bad["gain"] > 0  # the input is 3.6 px off: "before" is worse
    cfg = QualityConfig()
    cb, cg = content_check([bad], cfg), content_check([good], cfg)
    assert cg["n_windows"] == 4 and cg["n_contradicted"] == 0
    assert cb["n_windows"] == 4 and cb["n_contradicted"] == 2 and cb["share"] == 0.5
    assert {tuple(w["offset_px"]) for w in cb["contradicted"]} == {(0.0, -8.0)}
    assert all(w["window"][1] == 0 for w in cb["contradicted"])  # the top windows
    g = lattice_gcps(shift=(3.0, -2.0), noise=0.05)
    T = fit_transform("shift", g.ref_xy, g.mov_xy, g.weights())
    v = assess(g, T, cfg, valid=VALID, factor=FACTOR, similarity=[bad])
    assert v.status == "refused" and v.applied == "none"
    assert codes(v.reasons) == ["content_contradicts_warp"] and v.evidence["content"]["n_contradicted"] == 2
    data = v.reasons[0].data
    assert (data["n_contradicted"], data["n_windows"], data["offset_px"]) == (2, 4, [0.0, -8.0])
    assert assess(g, T, cfg, valid=VALID, factor=FACTOR, similarity=[good]).status == "aligned"


def _window(offset, at_warp=0.1, best=0.6, peak_z=8.0, on_border=False, n_px=10000):
    return {"window": [0, 0, 128, 128], "offset_px": list(offset), "distance_px": float(np.hypot(*offset)),
            "at_warp": at_warp, "best": best, "peak_z": peak_z, "on_border": on_border, "n_px": n_px, "search_px": 12}


def test_content_check_counts_only_distinct_located_peaks_away_from_the_warp():
    cfg = QualityConfig()
    wins = [_window((0, 0), at_warp=0.6),           # agrees
            _window((2, 0)),                        # too close to the warp (sub-window disagreement)
            _window((6, 0), on_border=True),        # a maximum on the search border: no located peak
            _window((6, 0), peak_z=3.0),            # no distinct peak (changed content, one straight edge)
            _window((6, 0), at_warp=0.55),          # hardly better than the warp
            _window((6, 0), n_px=2000),             # too few valid pixels: not judged
            _window((-5, 7))]                       # contradicts
    c = content_check([{"windows": wins}], cfg)
    assert c["n_windows"] == 6 and c["n_contradicted"] == 1 and c["contradicted"][0]["offset_px"] == [-5, 7]
    g = lattice_gcps(shift=(3.0, -2.0), noise=0.05)
    T = fit_transform("shift", g.ref_xy, g.mov_xy, g.weights())
    sim = [{"kind": "orientation", "before": 0.3, "after": 0.6, "gain": 0.3, "n_px": 1000, "mean_correction_px": 3.6,
            "windows": wins}]
    v = assess(g, T, cfg, valid=VALID, factor=FACTOR, similarity=sim)  # one window of six: a warning
    assert v.status == "aligned-with-warnings" and codes(v.warnings) == ["some_windows_contradict_warp"]
    assert v.warnings[0].data["n_contradicted"] == 1 and v.warnings[0].data["offset_px"] == [-5.0, 7.0]
    sim[0]["windows"] = wins + [_window((-5, 7))]  # two of seven (29 %): refused
    assert assess(g, T, cfg, valid=VALID, factor=FACTOR, similarity=sim).status == "refused"
    with pytest.raises(ConfigError, match="contradiction_z"):
        QualityConfig(contradiction_z=-1)


def test_gcp_sigma_is_calibrated_by_the_residuals():
    g = lattice_gcps(shift=(1.0, 1.0), noise=0.2, n_side=20, sigma2=0.01)  # the matcher says 0.1 px, truth 0.2
    T = fit_transform("shift", g.ref_xy, g.mov_xy, g.weights())
    sigma, f = gcp_sigma(T, g)
    # a-priori variance 0.01 / 0.8 (σ² / confidence) against a true 0.2² per axis: factor 3.2
    assert f == pytest.approx(0.04 / 0.0125, rel=0.2)
    assert np.median(sigma) == pytest.approx(0.2, rel=0.1)


def test_tile_map_geojson(tmp_path):
    from pyproj import CRS

    from ufm_coreg.geo.grid import GridSpec

    grid = GridSpec(CRS.from_epsg(32633).to_wkt(), (10.0, 0.0, 500000.0, 0.0, -10.0, 5800000.0), 512, 256)
    rows = [{"id": 0, "window": {"col": 0, "row": 0, "width": 256, "height": 256}, "status": "matched", "n_matches": 40,
             "n_kept": 30, "valid_fraction": 1.0},
            {"id": 1, "window": {"col": 256, "row": 0, "width": 256, "height": 256}, "status": "no matches",
             "n_matches": 0, "n_kept": 0, "valid_fraction": 0.9}]
    doc = tile_map(grid, rows, {"per_tile": {"0": [0.3, 0.4]}})
    assert [f["properties"]["success"] for f in doc["features"]] == [True, False]
    assert doc["features"][0]["properties"]["median_residual_px"] == pytest.approx(0.5)
    ring = np.array(doc["features"][1]["geometry"]["coordinates"][0])
    assert ring.shape == (17, 2) and np.allclose(ring[0], ring[-1])
    assert 14.9 < ring[:, 0].mean() < 15.1 and 52.2 < ring[:, 1].mean() < 52.4  # UTM 33N near (500 km, 5800 km)
    write_tile_map(tmp_path / "t.geojson", grid, rows)
    assert json.loads((tmp_path / "t.geojson").read_text())["type"] == "FeatureCollection"


def test_config_checks_and_floors():
    with pytest.raises(ConfigError, match="min_quality"):
        QualityConfig(min_quality="great")
    with pytest.raises(ConfigError, match="min_independent_gcps"):
        QualityConfig(min_independent_gcps=2.5)
    with pytest.raises(ConfigError, match="significance_alpha"):
        QualityConfig(significance_alpha=1.5)
    with pytest.raises(ConfigError, match="significance_z"):
        QualityConfig(significance_z=-1.0)
    assert systematic_floor(("optical", "nir")) == 0.35 and systematic_floor(("optical", "optical")) == 0.35
    assert systematic_floor(("sar", "optical")) == 0.5


def test_tile_agreement_rests_on_every_filtered_gcp_when_the_fit_used_a_capped_subset():
    """A tile whose few kept GCPs miss the fit by > 1 px by chance warns; measured on all the tile's
    filtered GCPs (what the engine passes as ``tile_gcps`` when the fit cap thinned them) it does not,
    while a tile that is really off still does."""
    g = lattice_gcps(shift=(2.0, -1.0), noise=0.05, n_side=24)
    T = fit_transform("shift", g.ref_xy, g.mov_xy, g.weights())
    tile0 = np.flatnonzero(g.tile_id == 0)
    capped = np.zeros(len(g), bool)
    capped[::6] = True  # the fit cap keeps one GCP in six, and four in tile 0
    few = tile0[capped[tile0]][:4]
    capped[tile0] = False
    capped[few] = True
    unlucky = GCPSet(g.ref_xy, g.mov_xy.copy(), g.confidence, g.sigma2, g.tile_id)
    unlucky.mov_xy[few] += np.array([-1.2, 0.5])  # the tile's kept points miss by 1.3 px
    kept = unlucky.subset(capped)
    v = assess(kept, T, QualityConfig(), valid=VALID, factor=FACTOR)
    assert "tile_disagreement" in codes(v.warnings)
    v_all = assess(kept, T, QualityConfig(), valid=VALID, factor=FACTOR, tile_gcps=unlucky)
    assert "tile_disagreement" not in codes(v_all.warnings)
    assert v_all.evidence["tiles"]["max_px"] < 0.2
    off = GCPSet(g.ref_xy, g.mov_xy.copy(), g.confidence, g.sigma2, g.tile_id)
    off.mov_xy[tile0] += np.array([-1.2, 0.5])  # the whole tile is off
    v_off = assess(off.subset(capped), T, QualityConfig(), valid=VALID, factor=FACTOR, tile_gcps=off)
    tile = [w for w in v_off.warnings if w.code == "tile_disagreement"]
    assert len(tile) == 1 and tile[0].data["tile"] == 0
    assert tile[0].data["median_residual_px"] == pytest.approx(1.30, abs=0.005)


def test_every_code_is_documented_for_scripts():
    """docs/trust.md ("Codes for scripts") lists every code of the catalogue with its data fields."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "trust.md").read_text(encoding="utf-8")
    section = doc[doc.index("## Codes for scripts"):doc.index("## The evidence and its thresholds")]
    rows = {line.split("|")[1].strip().strip("`"): line.split("|")[3] for line in section.splitlines()
            if line.startswith("| `")}
    assert set(CODES) - {"other"} == set(rows)
    for code, data in rows.items():
        assert all(f"`{name}`" in data for name in data_fields(code)), (code, data)
