"""Pair metrics against values worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ufm_coreg.eval import metrics
from ufm_coreg.eval.metrics import (
    corner_error,
    homography_auc,
    hv_rmse,
    mma,
    reprojection_errors,
)
from ufm_coreg.geo.homography import apply_homography, estimate_homography
from ufm_coreg.eval.pairs import translation


def test_auc_truth_is_100_and_20px_is_0():
    H_gt = np.array([[0.98, -0.1, 12.0], [0.1, 0.98, -7.0], [1e-5, -2e-5, 1.0]])
    shape = (240, 320)
    errors = [corner_error(H_gt.copy(), H_gt, shape) for _ in range(5)]
    assert errors == [0.0] * 5
    assert homography_auc(errors) == pytest.approx([100.0, 100.0, 100.0])
    shifted = translation(20.0, 0.0) @ H_gt  # every corner lands 20 px away
    e20 = corner_error(shifted, H_gt, shape)
    assert e20 == pytest.approx(20.0)
    assert homography_auc([e20] * 4, (3, 5, 10)) == [0.0, 0.0, 0.0]


def test_auc_by_hand():
    # errors 1, 2, 4, inf -> recall steps 0.25 at 1, 0.5 at 2, 0.75 at 4
    # t=3: area = 0.125 + 0.375 + 0.5 = 1.0 -> 1/3; t=5: 0.125 + 0.375 + 1.25 + 0.75 = 2.5 -> 1/2
    auc = homography_auc([4.0, float("inf"), 1.0, 2.0], (3, 5))
    assert auc == pytest.approx([100.0 / 3.0, 50.0])
    # NaN counts as a failure, order does not matter, empty gives zeros
    assert homography_auc([2.0, 1.0, float("nan"), 4.0], (3, 5)) == pytest.approx(auc)
    assert homography_auc([], (3,)) == [0.0]
    # a single error e < t: area = t - e/2 ... recall 1 from e on, ramp 0->1 on [0, e]
    assert homography_auc([2.0], (10,)) == pytest.approx([(10 - 1.0) / 10 * 100])


def test_mma_by_hand():
    H = translation(2.0, -1.0)
    k0 = np.array([[10.0, 10.0], [20.0, 5.0], [0.0, 0.0], [7.0, 3.0]])
    k1 = apply_homography(H, k0) + np.array([[0.0, 0.0], [1.5, 0.0], [0.0, -3.5], [12.0, 0.0]])
    got = mma(k0, k1, H, range(1, 11))
    want = [0.25, 0.5, 0.5, 0.75, 0.75, 0.75, 0.75, 0.75, 0.75, 0.75]
    np.testing.assert_allclose(got, want)
    assert mma(k0, k1, H, [1.5, 3.5])[0] == 0.5 and mma(k0, k1, H, [3.5])[0] == 0.75  # <= t counts
    np.testing.assert_array_equal(mma(np.zeros((0, 2)), np.zeros((0, 2)), H), np.zeros(10))


def test_reprojection_errors_are_signed_in_image1():
    H = translation(5.0, 0.0)
    e = reprojection_errors([[1.0, 1.0]], [[4.0, 3.0]], H)
    np.testing.assert_allclose(e, [[2.0, -2.0]])  # H(p) - k1 = (6, 1) - (4, 3)
    with pytest.raises(ValueError):
        reprojection_errors([[0, 0]], [[0, 0], [1, 1]], H)


def test_hv_rmse_by_hand():
    H = np.eye(3)
    k0 = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]])
    err = np.array([[0.5, 0.0], [0.0, -0.5], [0.9, 0.9], [1.5, 0.0]])  # last one |dx| >= 1: excluded
    k1 = k0 - err  # H(k0) - k1 = err
    h, v, hv = hv_rmse(k0, k1, H)
    assert h == pytest.approx(math.sqrt((0.25 + 0 + 0.81) / 3))
    assert v == pytest.approx(math.sqrt((0 + 0.25 + 0.81) / 3))
    assert hv == pytest.approx(math.sqrt((0.25 + 0.25 + 1.62) / 3))
    assert hv > max(h, v)  # the total exceeds each component
    assert all(math.isnan(x) for x in hv_rmse(k0[3:], k1[3:], H))
    assert all(math.isnan(x) for x in hv_rmse(np.zeros((0, 2)), np.zeros((0, 2)), H))


def test_corner_error_by_hand():
    shape = (11, 21)  # corners (0,0) (20,0) (20,10) (0,10)
    assert corner_error(translation(3.0, 4.0), np.eye(3), shape) == pytest.approx(5.0)
    S2 = np.diag([2.0, 2.0, 1.0])  # corners go to (0,0) (40,0) (40,20) (0,20)
    want = (0 + 20 + math.hypot(20, 10) + 10) / 4
    assert corner_error(S2, np.eye(3), shape) == pytest.approx(want)
    assert corner_error(np.eye(3), S2, shape) == pytest.approx(want)  # symmetric in image1 px
    assert corner_error(None, np.eye(3), shape) == math.inf
    # degenerate estimate (a corner sent to infinity)
    assert corner_error(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 0.0]]), np.eye(3), shape) == math.inf


@pytest.mark.parametrize("model,H", [
    ("homography", np.array([[1.02, 0.03, 5.0], [-0.02, 0.97, -3.0], [2e-5, -1e-5, 1.0]])),
    ("affine", np.array([[1.02, 0.05, 5.0], [-0.02, 0.97, -3.0], [0.0, 0.0, 1.0]])),
    ("similarity", translation(4.0, -2.0) @ np.array([[0.99, -0.087, 0], [0.087, 0.99, 0], [0, 0, 1.0]])),
])
def test_estimate_homography_recovers_model_with_outliers(model, H):
    rng = np.random.default_rng(3)
    k0 = rng.uniform(0, 300, (120, 2))
    k1 = apply_homography(H, k0) + rng.normal(0, 0.3, (120, 2))
    k1[:30] += rng.uniform(20, 80, (30, 2))  # 25 % outliers
    H_est, inl = estimate_homography(k0, k1, "magsac", 3.0, model=model)
    assert H_est is not None and H_est.shape == (3, 3)
    assert corner_error(H_est, H, (300, 300)) < 0.5
    assert inl.dtype == bool and inl.shape == (120,)
    assert not inl[:30].any() and inl[30:].mean() > 0.95


def test_estimate_homography_failures():
    H, inl = estimate_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    assert H is None and inl.shape == (3,) and not inl.any()
    H, inl = estimate_homography(np.zeros((0, 2)), np.zeros((0, 2)), model="similarity")
    assert H is None and inl.shape == (0,)
    with pytest.raises(ValueError, match="unknown model"):
        estimate_homography(np.zeros((5, 2)), np.zeros((5, 2)), model="poly")
    with pytest.raises(ValueError, match="unknown robust method"):
        estimate_homography(np.zeros((5, 2)), np.zeros((5, 2)), method="guess")
    # plain least squares keeps everything as an inlier
    k0 = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [5, 5.0]])
    H, inl = estimate_homography(k0, k0 + [1.0, 2.0], "lsq")
    np.testing.assert_allclose(H, translation(1.0, 2.0), atol=1e-6)
    assert inl.all()


def _noisy_matches(H, n, rng, sigma=1.0, box=(0, 0, 300, 300), outliers=0):
    x0, y0, x1, y1 = box
    k0 = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    k1 = apply_homography(H, k0) + rng.normal(0, sigma, (n, 2))
    if outliers:
        k1[:outliers] = rng.uniform(0, 900, (outliers, 2))
    return k0, k1


def test_select_model_keeps_a_similarity_when_the_matches_cover_a_corner():
    """Noisy matches of a 3° similarity, all in the top-left third of a 900² image: the free
    homography extrapolates its noise to the far corners, the GRIC choice does not."""
    from ufm_coreg.eval.metrics import select_model

    c, s = math.cos(math.radians(3)), math.sin(math.radians(3))
    H = np.array([[1.03 * c, -1.03 * s, 12.0], [1.03 * s, 1.03 * c, -7.0], [0, 0, 1.0]])
    rng = np.random.default_rng(3)
    free, chosen = [], []
    for _ in range(10):
        k0, k1 = _noisy_matches(H, 150, rng, sigma=1.0, outliers=30)
        Hh, _ = estimate_homography(k0, k1, "magsac", 3.0)
        Hs, inl, name = select_model(k0, k1, 3.0)
        assert name == "similarity" and inl[30:].mean() > 0.85 and not inl[:30].any()
        free.append(corner_error(Hh, H, (900, 900)))
        chosen.append(corner_error(Hs, H, (900, 900)))
    assert np.median(chosen) < 2.0 and np.median(chosen) < 0.5 * np.median(free), (chosen, free)


def test_select_model_keeps_the_perspective_that_is_there():
    from ufm_coreg.eval.metrics import select_model

    H = np.array([[0.95, 0.08, 20.0], [-0.05, 1.1, 5.0], [4e-4, 2e-4, 1.0]])
    rng = np.random.default_rng(5)
    k0, k1 = _noisy_matches(H, 300, rng, sigma=0.5, box=(0, 0, 600, 600))
    Hs, inl, name = select_model(k0, k1, 3.0)
    assert name == "homography" and corner_error(Hs, H, (600, 600)) < 1.0
    A = np.array([[1.02, 0.06, 20.0], [-0.04, 0.97, 5.0], [0, 0, 1.0]])  # shear: not a similarity
    k0, k1 = _noisy_matches(A, 300, rng, sigma=0.5, box=(0, 0, 600, 600))
    _, _, name = select_model(k0, k1, 3.0)
    assert name == "affine"
    H3, inl3, name3 = select_model(k0[:3], k1[:3], 3.0)
    assert H3 is None and name3 is None and not inl3.any()


def test_the_homography_functions_are_reexported_from_eval_metrics():
    """ufm_coreg.eval.metrics re-exports the geometry functions of ufm_coreg.geo.homography."""
    assert metrics.estimate_homography is estimate_homography
    assert metrics.apply_homography is apply_homography
