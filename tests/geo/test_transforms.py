"""Transform fitting, serialisation, model choice and residual statistics."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ufm_coreg.errors import ConfigError, TooFewGCPsError
from ufm_coreg.geo.gcps import GCPSet
from ufm_coreg.geo.transforms import (
    KINDS,
    MIN_POINTS,
    PolyTransform,
    ShiftTransform,
    Transform,
    affine_from_matrix,
    ce90,
    fit_transform,
    invert_points,
    residuals,
    rmse,
    select_transform,
)

W = H = 1000.0


def _pts(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, W, (n, 2))


def _affine_truth(p):
    a, s = np.deg2rad(0.3), 1.002
    c, sn = np.cos(a) * s, np.sin(a) * s
    x, y = p[:, 0] - 500, p[:, 1] - 500
    return np.column_stack([500 + c * x - sn * y + 2.5, 500 + sn * x + c * y - 1.25])


def _poly2_truth(p):
    u, v = (p[:, 0] - 500) / 500, (p[:, 1] - 500) / 500
    return p + np.column_stack([1.0 + 3 * u * u - 1.5 * u * v + 0.5 * v, -2.0 + 2.5 * v * v + u])


def _poly3_truth(p):
    u, v = (p[:, 0] - 500) / 500, (p[:, 1] - 500) / 500
    return _poly2_truth(p) + np.column_stack([1.5 * u**3 - v**2 * u, 1.2 * v**3 + 0.5 * u * u * v])


def test_each_kind_recovers_its_own_family_exactly():
    p, q = _pts(), _pts(500, seed=1)
    cases = {
        "shift": lambda x: x + np.array([3.25, -1.5]),
        "affine": _affine_truth,
        "poly2": _poly2_truth,
        "poly3": _poly3_truth,
    }
    for kind, truth in cases.items():
        T = fit_transform(kind, p, truth(p))
        assert T.kind == kind
        assert np.abs(T(q) - truth(q)).max() < 1e-6, kind
    # the TPS interpolates a smooth field closely between the points
    T = fit_transform("tps", p, _poly3_truth(p), smoothing=0.0)
    inner = q[(q > 100).all(1) & (q < 900).all(1)]
    assert rmse(T(inner) - _poly3_truth(inner)) < 0.01


def test_weighted_least_squares_and_direction():
    p = _pts(100)
    mov = p + np.array([2.0, 1.0])  # moving content displaced by +(2, 1): T(p) = p + d
    mov_bad = mov.copy()
    mov_bad[0] += 50.0
    w = np.ones(100)
    w[0] = 1e-9
    T = fit_transform("shift", p, mov_bad, w)
    assert np.allclose(T.shift, [2.0, 1.0], atol=1e-6)
    assert np.allclose(T(np.array([[10.0, 20.0]])), [[12.0, 21.0]])
    Tu = fit_transform("shift", p, mov_bad)  # unweighted: pulled by the outlier
    assert np.abs(Tu.shift - [2.0, 1.0]).max() > 0.4


def test_serialisation_round_trip_all_kinds():
    p = _pts(120)
    mov = _poly2_truth(p) + np.random.default_rng(3).normal(0, 0.05, p.shape)
    q = _pts(200, seed=4)
    for kind in KINDS:
        T = fit_transform(kind, p, mov)
        d = json.loads(json.dumps(T.to_dict()))
        assert d["kind"] == kind
        T2 = Transform.from_dict(d)
        assert np.allclose(T2(q), T(q), atol=1e-9), kind
        assert T2.n_params == T.n_params
    with pytest.raises(ConfigError, match="unknown transform kind"):
        Transform.from_dict({"kind": "spline9"})


def test_too_few_and_degenerate_points_raise():
    p = _pts(5)
    with pytest.raises(TooFewGCPsError, match="poly2"):
        fit_transform("poly2", p, p)
    line = np.column_stack([np.arange(10.0), 2 * np.arange(10.0)])
    with pytest.raises(TooFewGCPsError, match="degenerate"):
        fit_transform("affine", line, line + 1)
    with pytest.raises(TooFewGCPsError):
        fit_transform("shift", np.zeros((0, 2)), np.zeros((0, 2)))
    with pytest.raises(ConfigError, match="unknown transform"):
        fit_transform("poly9", p, p)
    assert MIN_POINTS["shift"] == 1 and MIN_POINTS["affine"] == 3 and MIN_POINTS["poly2"] == 6
    # non-finite points are ignored, not propagated
    p2 = _pts(20)
    mov = p2 + 1.0
    mov[3] = np.nan
    assert np.allclose(fit_transform("shift", p2, mov).shift, [1.0, 1.0])


def test_affine_matrix_inverse_and_point_inversion():
    p = _pts(50)
    T = fit_transform("affine", p, _affine_truth(p))
    m = T.matrix()
    assert m.shape == (2, 3)
    assert np.allclose((m[:, :2] @ p.T).T + m[:, 2], T(p))
    Ti = T.inverse()
    assert np.allclose(Ti(T(p)), p, atol=1e-9)
    A = affine_from_matrix(m, centre=(10.0, 20.0), scale=300.0)
    assert np.allclose(A(p), T(p))
    S = ShiftTransform([1.5, -2.0])
    assert np.allclose(S.inverse()(S(p)), p)
    P3 = fit_transform("poly3", p, _poly3_truth(p))
    q = _pts(100, seed=9)
    assert np.abs(P3(invert_points(P3, q)) - q).max() < 1e-6
    assert isinstance(T, PolyTransform) and T.inverse().kind == "affine"


def test_vectorised_on_a_million_points_in_chunks():
    p = _pts(60)
    for kind in ("poly3", "tps"):
        T = fit_transform(kind, p, _poly2_truth(p))
        big = np.random.default_rng(5).uniform(0, W, (1_000_000 if kind == "poly3" else 300_000, 2))
        out = T(big)
        assert out.shape == big.shape and np.isfinite(out).all()
        idx = np.array([0, 262143, 262144, len(big) - 1])  # chunk boundaries
        assert np.allclose(out[idx], T(big[idx]))
    # (H, W, 2) grids keep their shape
    g = np.stack(np.meshgrid(np.arange(4.0), np.arange(3.0)), -1)
    assert fit_transform("affine", p, _affine_truth(p))(g).shape == (3, 4, 2)


def test_tps_smoothing_auto_is_chosen_and_explicit_works():
    rng = np.random.default_rng(6)
    p = _pts(200)
    mov = _poly2_truth(p) + rng.normal(0, 0.2, p.shape)
    q = _pts(500, seed=7)
    T_auto = fit_transform("tps", p, mov)
    T_interp = fit_transform("tps", p, mov, smoothing=1e-9)
    assert T_auto.smoothing > 1e-6
    assert 3 < T_auto.effective_dof < 200
    # GCV smoothing generalises better than exact interpolation of noisy points
    assert rmse(T_auto(q) - _poly2_truth(q)) < rmse(T_interp(q) - _poly2_truth(q))
    assert rmse(T_auto(q) - _poly2_truth(q)) < 0.12
    # many GCPs are merged into weighted cell means before the O(N³) fit
    big = _pts(3000, seed=10)
    Tb = fit_transform("tps", big, _poly2_truth(big) + rng.normal(0, 0.2, big.shape), max_points=400)
    assert 100 < len(Tb.centres) <= 400
    assert rmse(Tb(q) - _poly2_truth(q)) < 0.05
    with pytest.raises(ConfigError):
        fit_transform("tps", p, mov, smoothing="lots")
    with pytest.raises(ConfigError, match="unknown options"):
        fit_transform("affine", p, mov, smoothing=1.0)


def test_select_transform_prefers_simple_models():
    rng = np.random.default_rng(8)
    p = _pts(300)
    noise = rng.normal(0, 0.1, p.shape)
    picks = {}
    for name, truth in (
        ("shift", lambda x: x + np.array([4.0, -3.0])),
        ("affine", _affine_truth),
        ("poly2", _poly2_truth),
    ):
        T, rep = select_transform(p, truth(p) + noise)
        picks[name] = rep["chosen"]
        assert set(rep) >= {"chosen", "reason", "cv_rmse_px", "n_points"}
        assert rep["n_points"] == 300 and isinstance(rep["reason"], str) and rep["reason"]
        assert T.kind == rep["chosen"]
        assert all(v is None or v > 0 for v in rep["cv_rmse_px"].values())
    assert picks == {"shift": "shift", "affine": "affine", "poly2": "poly2"}
    # deterministic
    _, r1 = select_transform(p, _poly2_truth(p) + noise, seed=0)
    _, r2 = select_transform(p, _poly2_truth(p) + noise, seed=0)
    assert r1 == r2


def test_select_transform_skips_kinds_without_enough_points():
    p = _pts(20)
    T, rep = select_transform(p, _affine_truth(p))
    assert rep["cv_rmse_px"]["poly3"] is None and "poly3" in rep["skipped"]
    assert rep["cv_rmse_px"]["tps"] is None
    assert rep["chosen"] == "affine"
    T, rep = select_transform(p[:2], p[:2] + 1.0)
    assert rep["chosen"] == "shift" and "too few" in rep["reason"]
    with pytest.raises(TooFewGCPsError):
        select_transform(np.zeros((0, 2)), np.zeros((0, 2)))
    with pytest.raises(ConfigError):
        select_transform(p, p, candidates=("shift", "spline"))


def test_select_transform_reports_why_a_kind_is_not_scored():
    p = _pts(60)
    line = np.c_[p[:, 0], 0.5 * p[:, 0]]  # on one line: the affine is degenerate, the shift is not
    _, rep = select_transform(line, line + [2.0, 1.0], candidates=("shift", "affine"))
    assert rep["chosen"] == "shift" and rep["cv_rmse_px"]["affine"] is None
    assert rep["skipped"] == {"affine": "the points are degenerate for this kind (e.g. on one line)"}
    assert rep["cv"]["n_scored"] == {"shift": 60} and rep["folds"] == 60
    # neighbourhoods larger than the scene: no point is predicted from outside its own, so no kind
    # is scored and the simplest candidate is fitted without cross-validation
    T, rep = select_transform(p, _affine_truth(p), candidates=("shift", "affine"), buffer_px=5000.0)
    assert rep["skipped"]["shift"] == "only 0 of 60 points could be predicted from outside their 5000-px neighbourhoods"
    assert rep["cv_rmse_px"] == {"shift": None, "affine": None} and rep["cv"]["n_scored"] == {"shift": 0, "affine": 0}
    assert rep["chosen"] == "shift" == T.kind
    assert rep["reason"] == "only 60 GCPs, too few to cross-validate; using the simplest candidate shift"
    _, rep = select_transform(p, _affine_truth(p), candidates=("shift", "affine"), buffer_px=400.0)
    assert rep["chosen"] == "affine" and rep["skipped"] == {} and rep["cv"]["buffer_px"] == 400.0
    assert rep["reason"].startswith("affine lowers the cross-validated RMSE from 3.197 px (shift) to 0.000 px")


def test_an_unknown_candidate_is_a_config_error_and_a_value_error():
    with pytest.raises(ValueError, match="at least one candidate") as err:
        select_transform(_pts(20), _pts(20), candidates=())
    assert isinstance(err.value, ConfigError) and err.value.exit_code == 2


def test_residuals_rmse_ce90():
    g = GCPSet(np.zeros((4, 2)), np.array([[3.0, 4.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]))
    T = ShiftTransform([0.0, 0.0])
    res = residuals(T, g)
    assert np.allclose(res, -g.mov_xy)  # T(ref) - mov
    assert rmse(res) == pytest.approx(np.sqrt((25 + 0 + 1 + 1) / 4))
    r = np.hypot(res[:, 0], res[:, 1])
    assert ce90(res) == pytest.approx(np.percentile(r, 90))
    assert np.isnan(rmse(np.zeros((0, 2)))) and np.isnan(ce90(np.zeros((0, 2))))
    assert np.allclose(residuals(T, (g.ref_xy, g.mov_xy)), res)


def test_gcpset_basics():
    g = GCPSet(np.arange(10.0).reshape(5, 2), np.arange(10.0).reshape(5, 2) + 1, tile_id=3)
    assert len(g) == 5 and (g.tile_id == 3).all() and (g.sigma2 == 0.25).all()
    assert np.allclose(g.displacement(), 1.0)
    s = g.subset(np.array([True, False, True, False, False]))
    assert len(s) == 2 and np.allclose(s.ref_xy[1], [4.0, 5.0])
    assert len(g.subset([4, 0])) == 2
    c = GCPSet.concat([g, s, GCPSet.empty()])
    assert len(c) == 7 and c.tile_id.dtype == np.int64
    assert len(GCPSet.concat([])) == 0
    assert np.allclose(GCPSet.from_dict(json.loads(json.dumps(g.to_dict()))).mov_xy, g.mov_xy)
    w = GCPSet(np.zeros((2, 2)), np.zeros((2, 2)), [1.0, 0.5], [1e-6, 1.0]).weights()
    assert w[0] == pytest.approx(1.0 / 0.0025) and w[1] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="N rows"):
        GCPSet(np.zeros((3, 2)), np.zeros((2, 2)))


# --------------------------------------------------------------------------------------------------
# spatial cross-validation and the auto choice on engine-like GCPs
# --------------------------------------------------------------------------------------------------


def _engine_like_gcps(truth, noise="correlated", seed=0, step=32.0, size=1280):
    """GCPs as the engine makes them: a jittered lattice of ``step`` px (one per thinning cell)
    with 0.1 px errors. ``noise="correlated"``: half of the error is a smooth random field
    (correlation length ~30 px, as overlapping correlation patches give) and every point is seen
    again, 0-3 px away, by an overlapping tile with nearly the same error."""
    import cv2

    rng = np.random.default_rng(seed)
    g = (np.arange(size // step) + 0.5) * step
    ref = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.uniform(-8, 8, (len(g) ** 2, 2))
    err = rng.normal(0, 0.1, ref.shape)
    if noise == "correlated":
        field = [cv2.GaussianBlur(rng.normal(size=(size, size)).astype(np.float32), (0, 0), 20) for _ in range(2)]
        ix = np.clip(ref.astype(int), 0, size - 1)
        err = 0.5 * err + np.stack([f[ix[:, 1], ix[:, 0]] / f.std() * 0.1 for f in field], 1)
    mov = truth(ref) + err
    if noise == "correlated":
        dd = rng.uniform(-3, 3, ref.shape)
        ref2 = ref + dd
        ref, mov = np.concatenate([ref, ref2]), np.concatenate([mov, truth(ref2) + err + rng.normal(0, 0.02, err.shape)])
    return ref, mov


def _affine_1280(p):
    a, s = np.deg2rad(0.3), 1.002
    c, sn = np.cos(a) * s, np.sin(a) * s
    x, y = p[:, 0] - 640, p[:, 1] - 640
    return np.column_stack([640 + c * x - sn * y + 1.3, 640 + sn * x + c * y - 0.8])


def _poly2_1280(p):
    u, v = (p[:, 0] - 640) / 640, (p[:, 1] - 640) / 640
    return p + np.column_stack([1.0 + 1.5 * u * u + 0.8 * u * v - 0.6 * v, -0.5 + 1.2 * v * v - 1.0 * u * u + 0.7 * u])


def test_spatial_cv_residuals_equal_explicit_refits():
    """The closed-form held-out residuals (leave-out lemma) equal fits without each neighbourhood."""
    from ufm_coreg.geo import transforms as tr
    from ufm_coreg.geo.spatial_cv import Neighbourhoods, Smoother, held_out

    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 1000, (120, 2))
    mov = _poly2_truth(ref) + rng.normal(0, 0.3, ref.shape)
    ref, mov, w = tr._prepare(ref, mov, rng.uniform(0.2, 3.0, 120))
    centre, scale = tr._normalisation(ref)
    uv, disp = (ref - centre) / scale, mov - ref
    blocks = Neighbourhoods(ref, 120.0)
    T, sm_tps, lam, _ = tr._fit_tps(ref, uv, disp, w, centre, scale, smoothing=0.05, max_points=50)
    x_tps, omega, _ = tr._tps_design(uv, T.centres)
    cases = [(tr._design(uv, 2), None, Smoother(tr._design(uv, 2), w, disp), 0.0), (x_tps, omega, sm_tps, lam)]
    for x, om, sm, lam_ in cases:
        closed = held_out(sm, blocks, lam_)
        assert np.isfinite(closed).all()
        for i in range(0, 120, 7):
            keep = ~np.isin(np.arange(120), blocks.idx[i][blocks.valid[i]])
            a = x[keep].T @ (w[keep, None] * x[keep]) + (0 if om is None else lam_ * om)
            beta = np.linalg.solve(a, x[keep].T @ (w[keep, None] * disp[keep]))
            np.testing.assert_allclose(closed[i], x[i] @ beta - disp[i], atol=1e-8)
    # the neighbourhoods: every point within the buffer of a held-out point is left out with it
    i = 5
    d = np.hypot(*(ref - ref[i]).T)
    assert set(blocks.idx[i][blocks.valid[i]].tolist()) == set(np.flatnonzero(d <= 120.0).tolist())


@pytest.mark.parametrize("noise", ["independent", "correlated"])
def test_auto_chooses_affine_for_a_pure_affine_warp(noise):
    """Noisy GCPs of a pure affine warp: auto picks affine, not poly3 and not a TPS fitted to the
    noise (random K-fold CV with GCV smoothing chose a TPS with ~1300 effective parameters on the
    correlated case)."""
    import time

    ref, mov = _engine_like_gcps(_affine_1280, noise)
    t = time.perf_counter()
    T, rep = select_transform(ref, mov)
    seconds = time.perf_counter() - t
    print(f"\nbenchmark select_transform: {len(ref)} GCPs ({noise} noise), {seconds:.2f} s, chose {rep['chosen']}, "
          f"CV RMSE {({k: None if v is None else round(v, 3) for k, v in rep['cv_rmse_px'].items()})}")
    assert rep["chosen"] == "affine", rep["reason"]
    assert all(rep["cv_rmse_px"][k] is not None for k in KINDS)
    assert rep["cv"]["n_scored"]["tps"] == len(ref)
    q = np.random.default_rng(3).uniform(100, 1180, (500, 2))
    assert rmse(T(q) - _affine_1280(q)) < 0.02


@pytest.mark.parametrize("noise", ["independent", "correlated"])
def test_auto_chooses_poly2_for_a_second_order_distortion(noise):
    ref, mov = _engine_like_gcps(_poly2_1280, noise, seed=1)
    T, rep = select_transform(ref, mov)
    assert rep["chosen"] == "poly2", rep["reason"]
    q = np.random.default_rng(4).uniform(100, 1180, (500, 2))
    assert rmse(T(q) - _poly2_1280(q)) < 0.03


def test_tps_wins_only_where_it_predicts_held_out_points_better():
    """A smooth bump no polynomial of degree ≤ 3 follows: the TPS is chosen, with smoothing."""
    def bump(p):
        r2 = ((p - 640.0) ** 2).sum(1) / 200.0**2
        return p + np.column_stack([1.5 * np.exp(-r2), -1.0 * np.exp(-r2)])

    ref, mov = _engine_like_gcps(bump, "independent", seed=2)
    T, rep = select_transform(ref, mov)
    assert rep["chosen"] == "tps", rep["reason"]
    assert 6 < rep["tps"]["effective_dof"] < 0.5 * len(ref)
    q = np.random.default_rng(5).uniform(100, 1180, (500, 2))
    assert rmse(T(q) - bump(q)) < 0.05


def test_cv_buffer_is_at_least_the_matcher_support():
    """The spatial-CV buffer: 1.5 mean GCP spacings, or the matcher's patch/template side when larger
    (matches closer than it share pixels), never more than a fifth of the extent."""
    from ufm_coreg.geo.spatial_cv import cv_buffer_px

    g = np.stack(np.meshgrid(np.arange(0, 1000, 32.0), np.arange(0, 1000, 32.0)), -1).reshape(-1, 2)
    base = cv_buffer_px(g)
    assert base == pytest.approx(1.5 * 992 / 32, rel=0.05)  # 1.5 spacings of a 32-px lattice
    assert cv_buffer_px(g, 96.0) == 96.0
    assert cv_buffer_px(g, 10.0) == base
    assert cv_buffer_px(g, 500.0) == pytest.approx(992 / 5)
    mov = g + np.array([1.5, -0.5])
    _, rep = select_transform(g, mov, candidates=("shift", "affine"), min_buffer_px=96.0)
    assert rep["cv"]["buffer_px"] == 96.0
