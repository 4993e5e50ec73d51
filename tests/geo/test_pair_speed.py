"""The pair preset's speed settings: the integral-image template search (the same surfaces as the
per-template FFT), and the guided and fine passes that stop once the model is settled; the scene
preset runs none of them."""
from dataclasses import replace

import numpy as np
import pytest

from ufm_coreg.errors import ConfigError
from ufm_coreg.matching import guided
from ufm_coreg.matching.base import MatchResult
from ufm_coreg.matching.presets import PRESETS
from ufm_coreg.matching.structural import StructuralMatcher
from _alignment import apply_h, similarity


def _scene(seed: int, size: int) -> np.ndarray:
    """Random blocks and lines on a smooth background."""
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(0.5, 0.2, (size, size)).astype(np.float32), (0, 0), 12)
    for _ in range(size // 6):
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(8, 40, 2)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), float(rng.uniform(0, 1)), -1)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


@pytest.fixture
def pair():
    """image1 = image0 under 2°, 1.02 and (4, -3) px; H maps image0 pixels to image1 pixels; the
    moving image has an invalid corner."""
    import cv2

    n = 224
    img0 = _scene(4, n)
    H = similarity(2.0, 1.02, 4.0, -3.0, (n - 1) / 2)
    img1 = cv2.warpPerspective(img0, H, (n, n), flags=cv2.INTER_LINEAR)
    v1 = cv2.warpPerspective(np.ones((n, n), np.float32), H, (n, n)) > 0.999
    v0 = np.ones((n, n), bool)
    v0[:30, :50] = False
    return img0, img1, v0, v1, H


def _coarse(H, n, rng, noise=2.0, count=50):
    k0 = rng.uniform(50, n - 50, (count, 2))
    return MatchResult(k0, apply_h(H, k0) + rng.normal(0, noise, (count, 2)), np.full(count, 0.5), None, {})


@pytest.mark.parametrize("template,step,radius", [(32, 8, 4), (64, 16, 8), (48, 12, 3)])
def test_the_integral_image_search_gives_the_fft_search_matches(pair, template, step, radius):
    """box_search: the same templates, displacements to 1e-4 px, NCC-based confidence and sigma² to
    1e-4 relative, on a pair with invalid areas on both sides."""
    img0, img1, v0, v1, H = pair
    import cv2

    moved = cv2.warpPerspective(img0, H, img1.shape[::-1], flags=cv2.INTER_LINEAR)  # aligned to a few 0.1 px
    sm = StructuralMatcher(template_size=template, step=step, max_shift=0, search_radius=radius)
    f0, f1 = sm.features(moved, "optical", v1), sm.features(img1, "optical", v1)
    a, b = sm.match_features(f0, f1, v1, v1), sm.match_features(f0, f1, v1, v1, box_search=True)
    assert len(a) == len(b) > 20
    np.testing.assert_array_equal(a.keypoints1, b.keypoints1)
    assert np.abs(a.keypoints0 - b.keypoints0).max() < 1e-4
    assert np.abs(a.confidence - b.confidence).max() < 1e-4
    assert np.abs(a.sigma2 - b.sigma2).max() < 1e-4 * a.sigma2.max()


def test_the_integral_image_search_leaves_a_shift_search_to_the_fft(pair):
    """With a global shift to search (max_shift > 0) the templates are searched around it, not
    around zero: box_search changes nothing, bit for bit."""
    img0, img1, v0, v1, _ = pair
    sm = StructuralMatcher(template_size=48, step=24, max_shift=12)
    f0, f1 = sm.features(img0, "optical", v0), sm.features(img1, "optical", v1)
    a, b = sm.match_features(f0, f1, v0, v1), sm.match_features(f0, f1, v0, v1, box_search=True)
    assert len(a) > 10 and np.abs(a.extras["global_shift"]).max() >= 1
    np.testing.assert_array_equal(a.keypoints0, b.keypoints0)
    np.testing.assert_array_equal(a.confidence, b.confidence)


def _passes(monkeypatch):
    calls = []
    real = guided._match_resampled

    def counted(sm, *a):
        calls.append(sm.template_size)
        return real(sm, *a)

    monkeypatch.setattr(guided, "_match_resampled", counted)
    return calls


def test_a_settled_guided_pass_is_not_repeated(pair, monkeypatch):
    """settle_fraction: the first pass's templates agree with one homography on more than half the
    lattice, so the second pass is not run; its set is as accurate (median error below 0.2 px)."""
    img0, img1, v0, v1, H = pair
    res = _coarse(H, img0.shape[0], np.random.default_rng(0))
    calls = _passes(monkeypatch)
    full, info_full = guided.guided_rematch(img0, img1, ("optical", "optical"), v0, v1, res)
    assert len(calls) == 2 and "guided_settled" not in info_full
    calls.clear()
    out, info = guided.guided_rematch(img0, img1, ("optical", "optical"), v0, v1, res, settle_fraction=0.5)
    assert len(calls) == 1 and info["guided"] is True and info["guided_settled"] is True
    lattice = v1.sum() / 16.0 ** 2
    assert info["guided_agree"] >= 0.5 * lattice
    err = np.linalg.norm(apply_h(H, out.keypoints0) - out.keypoints1, axis=1)
    assert np.median(err) < 0.2
    # a fraction the first pass does not reach: both passes run
    calls.clear()
    _, info = guided.guided_rematch(img0, img1, ("optical", "optical"), v0, v1, res, settle_fraction=1.0)
    assert len(calls) == 2 and "guided_settled" not in info


def test_a_settled_fine_pass_is_not_repeated(pair, monkeypatch):
    """settle_px: a fine pass around an accurate model moves it by less than 0.5 px, so the second
    pass is not run (fine_passes 1; None: 2); the corner error stays below 0.3 px."""
    from ufm_coreg.eval.metrics import corner_error
    from ufm_coreg.geo.homography import estimate_homography

    img0, img1, v0, v1, H = pair
    res = _coarse(H, img0.shape[0], np.random.default_rng(1), noise=0.05, count=80)
    calls = _passes(monkeypatch)
    both, info_both = guided.fine_rematch(img0, img1, ("optical", "optical"), v0, v1, res)
    assert len(calls) == 2 and info_both["fine_passes"] == 2
    calls.clear()
    one, info = guided.fine_rematch(img0, img1, ("optical", "optical"), v0, v1, res, settle_px=0.5, box_search=True)
    assert len(calls) == 1 and info["fine"] is True and info["fine_passes"] == 1
    n = img1.shape[0]
    for r in (one, both):
        assert corner_error(estimate_homography(r.keypoints0, r.keypoints1, "magsac", 3.0)[0], H, (n, n)) < 0.3


def test_the_pair_preset_runs_the_speed_settings_and_the_scene_preset_none():
    assert (PRESETS["pair"].box_search, PRESETS["pair"].guided_settle, PRESETS["pair"].fine_settle_px) == (True, 0.5, 0.5)
    assert (PRESETS["scene"].box_search, PRESETS["scene"].guided_settle) == (False, None)
    assert PRESETS["scene"].fine_template is None  # the fine pass, and so fine_settle_px, is off there
    assert str(PRESETS["scene"]) == "scene" and str(PRESETS["pair"]) == "pair"
    assert replace(PRESETS["pair"], guided_settle="none", fine_settle_px="never").guided_settle is None
    with pytest.raises(ConfigError, match=r"guided_settle must be a fraction in \(0, 1\] or None, got 0"):
        replace(PRESETS["pair"], guided_settle=0)
    with pytest.raises(ConfigError, match="fine_settle_px must be a positive number of pixels or None, got -1"):
        replace(PRESETS["pair"], fine_settle_px=-1)
