"""Guided re-matching (ufm_coreg.matching.guided): a rough model from coarse matches, then dense CFOG
templates on the resampled pair; a model the templates do not confirm leaves the input alone."""
from dataclasses import replace

import numpy as np
import pytest

from ufm_coreg.matching.base import MatchResult
from ufm_coreg.matching.guided import fit_homography, guided_rematch
from _alignment import apply_h, similarity


def _scene(seed: int, size: int = 420) -> np.ndarray:
    """A synthetic scene: random blocks and lines (parcels and roads) on a smooth background."""
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(0.5, 0.2, (size, size)).astype(np.float32), (0, 0), 12)
    for _ in range(60):
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(10, 60, 2)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), float(rng.uniform(0, 1)), -1)
    for _ in range(15):
        p, q = rng.integers(0, size, 2), rng.integers(0, size, 2)
        cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), float(rng.uniform(0, 1)), 3)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


@pytest.fixture
def rotated_pair():
    """image0 = the scene; image1 = image0 rotated 4°, scaled 1.04 and shifted (12, -7) px:
    H maps image0 pixels to image1 pixels."""
    import cv2

    img0 = _scene(1)
    n = img0.shape[0]
    H = similarity(4.0, 1.04, 12.0, -7.0, (n - 1) / 2)
    img1 = cv2.warpPerspective(img0, H, (n, n), flags=cv2.INTER_LINEAR)
    valid1 = cv2.warpPerspective(np.ones((n, n), np.float32), H, (n, n)) > 0.999
    return img0, img1, np.ones((n, n), bool), valid1, H


def _coarse(H, n, rng, noise=2.5, outliers=0.3, count=60):
    """What a coarse matcher gives: points of image0 mapped by H, with noise and outliers."""
    k0 = rng.uniform(60, n - 60, (count, 2))
    k1 = apply_h(H, k0) + rng.normal(0, noise, (count, 2))
    bad = rng.random(count) < outliers
    k1[bad] = rng.uniform(0, n, (int(bad.sum()), 2))
    return MatchResult(k0, k1, np.full(count, 0.5), None, {"matcher": "coarse"})


def test_guided_rematch_recovers_rotation_and_scale_to_sub_pixel(rotated_pair):
    img0, img1, v0, v1, H = rotated_pair
    res = _coarse(H, img0.shape[0], np.random.default_rng(0))
    before = np.median(np.linalg.norm(apply_h(H, res.keypoints0) - res.keypoints1, axis=1))
    out, info = guided_rematch(img0, img1, ("optical", "optical"), v0, v1, res)
    assert info["guided"] is True and out.extras["guided"] is True
    err = np.linalg.norm(apply_h(H, out.keypoints0) - out.keypoints1, axis=1)
    assert before > 2.0
    assert np.median(err) < 0.2, np.median(err)
    assert (err < 1.0).mean() > 0.9
    assert len(out) > len(res)
    assert info["guided_agree"] > info["guided_agree_input"]
    assert out.sigma2 is not None and np.all(out.sigma2 > 0)
    assert out.extras["support_px"] == 64  # the default template


def test_guided_rematch_keeps_the_input_when_the_templates_do_not_confirm_the_model(rotated_pair):
    """image1 an unrelated scene, the input matches scattered about a (wrong) model: the templates
    find nothing that agrees with it, so the input comes back unchanged."""
    img0, _, v0, _, H = rotated_pair
    other = _scene(7)
    res = _coarse(H, img0.shape[0], np.random.default_rng(1), noise=2.5, outliers=0.3)
    out, info = guided_rematch(img0, other, ("optical", "sar"), v0, np.ones(other.shape, bool), res)
    assert info["guided"] is False and "did not confirm" in info["guided_reason"]
    assert out is res
    # the 16-px lattice's raw agreement would pass the rule (overlapping templates agree with each
    # other on any content); counted at the 24-px density it does not
    _, raw = guided_rematch(img0, other, ("optical", "sar"), v0, np.ones(other.shape, bool), res, step=16,
                            accept_step=16)
    assert raw["guided"] is True and raw["guided_agree"] == info["guided_agree"] > raw["guided_agree_input"]


def test_guided_rematch_needs_a_model():
    img = _scene(2, 200)
    v = np.ones(img.shape, bool)
    few = MatchResult(np.zeros((3, 2)), np.zeros((3, 2)), np.ones(3))
    out, info = guided_rematch(img, img, ("optical", "optical"), v, v, few)
    assert out is few and info["guided"] is False and "too few" in info["guided_reason"]
    rng = np.random.default_rng(3)
    scattered = MatchResult(rng.uniform(0, 200, (20, 2)), rng.uniform(0, 200, (20, 2)), np.ones(20))
    out, info = guided_rematch(img, img, ("optical", "optical"), v, v, scattered)
    assert out is scattered and info["guided"] is False


def test_fit_homography_recovers_a_similarity_and_flags_outliers():
    rng = np.random.default_rng(4)
    H = similarity(3.0, 0.97, 5.0, 2.0, 100.0)
    k0 = rng.uniform(0, 200, (50, 2))
    k1 = apply_h(H, k0)
    k1[:10] += 40.0
    Hf, inl = fit_homography(k0, k1, 1.0)
    assert inl[10:].all() and not inl[:10].any()
    assert np.abs(apply_h(Hf, k0[10:]) - k1[10:]).max() < 1e-2  # float32 points
    assert fit_homography(k0[:3], k1[:3], 1.0)[0] is None


def test_guided_rematch_leaves_consistent_input_alone(rotated_pair):
    """Input that already agrees with one model (≥ 90 % and ≥ 30 matches within 3 px) needs no
    rescue: it comes back unchanged, without the cost of re-matching."""
    img0, img1, v0, v1, H = rotated_pair
    res = _coarse(H, img0.shape[0], np.random.default_rng(2), noise=0.3, outliers=0.0, count=40)
    out, info = guided_rematch(img0, img1, ("optical", "optical"), v0, v1, res)
    assert out is res and info["guided"] is False and "already agree" in info["guided_reason"]
    assert info["guided_agree_input"] == 40
    # fewer than 30 such matches: re-matched (and kept, being denser)
    few = res.subset(np.arange(20))
    out, info = guided_rematch(img0, img1, ("optical", "optical"), v0, v1, few)
    assert info["guided"] is True and len(out) > 20


def test_scene_guided_step_gives_the_fit_what_it_can_use():
    """The engine's guided density: a one-tile scene keeps the 24-px lattice (SCENE_STEP; pairs get 16 px); on 64 tiles of
    512 px with a 1,000-point fit each tile gets at most 64 templates (4 × 1000 / 64 = 62.5, floor
    64), and the step is the smallest multiple-of-8 increase that gets there."""
    from ufm_coreg.matching.guided import _lattice_size, scene_guided_step

    assert scene_guided_step(1, 512, 1000) == 24
    s = scene_guided_step(64, 512, 1000)
    assert _lattice_size((512, 512), 64, s) <= 64 < _lattice_size((512, 512), 64, s - 8)
    assert scene_guided_step(16, 512, 1000) < s < 512
    assert _lattice_size((512, 512), 64, 24) == 19 * 19 and _lattice_size((512, 512), 64, 16) == 29 * 29


def test_guided_rematch_on_a_large_image_is_dense_and_sub_pixel(rotated_pair):
    """A 700-px image with a 4° rotation and 4 % scale: the returned set has the 16-px lattice's
    density over the valid part and sub-pixel accuracy."""
    import cv2

    img0, _, _, _, H = rotated_pair
    big0 = cv2.resize(img0, (700, 700), interpolation=cv2.INTER_CUBIC)
    S = np.diag([700 / 420, 700 / 420, 1.0])
    Hb = S @ H @ np.linalg.inv(S)
    big1 = cv2.warpPerspective(big0, Hb, (700, 700), flags=cv2.INTER_LINEAR)
    v1 = cv2.warpPerspective(np.ones((700, 700), np.float32), Hb, (700, 700)) > 0.999
    res = _coarse(Hb, 700, np.random.default_rng(5), noise=3.0, outliers=0.3, count=80)
    out, info = guided_rematch(big0, big1, ("optical", "optical"), np.ones((700, 700), bool), v1, res)
    assert info["guided"] is True
    err = np.linalg.norm(apply_h(Hb, out.keypoints0) - out.keypoints1, axis=1)
    assert np.median(err) < 0.2 and (err < 1.0).mean() > 0.9
    assert len(out) > 600  # the 16-px lattice over the valid part (the 24-px one held about 300)


def test_verify_matches_drops_what_the_pair_model_does_not_explain():
    """The UFM matcher's last step: of matches on one similarity (σ 0.3 px), 20 % moved 2.2–2.9 px
    (inside MAGSAC's 3 px, outside 2 px) and 20 % gross outliers, on the centre of the image only:
    exactly those two kinds are dropped, and the corner error of the evaluation's fit at least halves."""
    from ufm_coreg.eval.metrics import corner_error
    from ufm_coreg.geo.homography import estimate_homography
    from ufm_coreg.matching.guided import VERIFY_PX, verify_matches

    rng = np.random.default_rng(3)
    n, size = 100, 256
    H = similarity(3.0, 1.03, 8.0, -5.0, (size - 1) / 2)
    # templates cover the image's centre only (as 64-px templates do on a small crop)
    k0 = rng.uniform(64, size - 64, (n, 2))
    k1 = apply_h(H, k0) + rng.normal(0, 0.3, (n, 2))
    kind = rng.permutation(np.repeat([0, 1, 2], [60, 20, 20]))
    ang = rng.uniform(0, 2 * np.pi, n)
    k1[kind == 1] += (rng.uniform(2.2, 2.9, n)[:, None] * np.c_[np.cos(ang), np.sin(ang)])[kind == 1]
    k1[kind == 2] += 25 * np.c_[np.cos(ang), np.sin(ang)][kind == 2]
    res = MatchResult(k0, k1, np.full(n, 0.5), None, {"matcher": "test"})
    out = verify_matches(res)
    assert VERIFY_PX == 2.0 and out.extras["verified"] is True
    kind_out = np.array([kind[np.flatnonzero(k0[:, 0] == x)[0]] for x in out.keypoints0[:, 0]])
    # every good match stays, every gross outlier goes, and most of the 2-3 px ones (the fitted
    # model is itself off by a fraction of a pixel, so a few land just inside 2 px)
    assert (kind_out == 0).sum() == 60 and (kind_out == 2).sum() == 0 and (kind_out == 1).sum() <= 5
    assert out.extras["verify_dropped"] == n - len(out)
    ce = lambda r: corner_error(estimate_homography(r.keypoints0, r.keypoints1, "magsac", 3.0)[0], H, (size, size))  # noqa: E731
    assert ce(out) < 0.5 * ce(res), (ce(out), ce(res))
    # nothing to verify against: too few matches, or too few within the bound -> unchanged
    few = res.subset(np.arange(n) < 6)
    assert verify_matches(few) is few
    scattered = MatchResult(k0, rng.uniform(0, size, (n, 2)), np.full(n, 0.5), None, {})
    assert verify_matches(scattered, max_residual=0.01) is scattered
    assert verify_matches(res, max_residual=None) is res


def test_the_ufm_matcher_verifies_pairs_but_not_the_engines_tiles():
    """verify_px is on in the pair preset (2 px), off in the scene preset (the engine's tiles keep
    every match), can be turned off in a preset, and a bad value is a one-line ConfigError; it is a
    preset field, not a matcher option."""
    from ufm_coreg.errors import ConfigError
    from ufm_coreg.matching.registry import check_matcher_options
    from ufm_coreg.matching.ufm import PRESETS, Matcher
    from ufm_coreg.model import UFM, UFMConfig

    model = UFM(UFMConfig.preset("tiny"))
    assert Matcher(model, device="cpu").preset.verify_px == 2.0
    assert Matcher(model, device="cpu", preset="scene").preset.verify_px is None
    assert Matcher(model, device="cpu", preset=replace(PRESETS["pair"], verify_px=None)).preset.verify_px is None
    for bad in (0, -1, "abc"):
        with pytest.raises(ConfigError, match="verify_px must be a positive number"):
            replace(PRESETS["pair"], verify_px=bad)
    with pytest.raises(ConfigError, match="'verify_px' is a field of the UFM matcher's preset"):
        check_matcher_options("ufm", {"verify_px": None})


@pytest.fixture
def small_pair():
    """A 192-px crop (the size of the S1↔S2 validation crops) and the same scene under a small
    similarity (2°, 2 %, (4, −3) px): H maps image0 pixels to image1 pixels."""
    import cv2

    img0 = _scene(4, 192)
    H = similarity(2.0, 1.02, 4.0, -3.0, 95.5)
    img1 = cv2.warpPerspective(img0, H, (192, 192), flags=cv2.INTER_LINEAR)
    valid1 = cv2.warpPerspective(np.ones((192, 192), np.float32), H, (192, 192)) > 0.999
    return img0, img1, np.ones((192, 192), bool), valid1, H


def _centre_matches(H, rng, noise=0.8):
    """What the guided pass gives on a small crop: 64-px template centres only (32 px from every
    edge, every 16 px), each off by ``noise`` px."""
    g = np.arange(32, 161, 16, dtype=float)
    k0 = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    k1 = apply_h(H, k0) + rng.normal(0, noise, k0.shape)
    return MatchResult(k0, k1, np.full(len(k0), 0.5), None, {"matcher": "test"})


def test_fine_rematch_reaches_the_borders_and_cuts_the_corner_error(small_pair):
    """The fine pass: 32-px templates every 8 px around the pair's own homography. Its matches reach
    to within 20 px of the borders (the input: 32 px), are sub-pixel, and the evaluation's corner
    error falls from the input's (noisy centre-only matches) to below a third of it and 0.6 px."""
    from ufm_coreg.eval.metrics import corner_error
    from ufm_coreg.geo.homography import estimate_homography
    from ufm_coreg.matching.guided import FINE_RADIUS, FINE_STEP, FINE_TEMPLATE, fine_rematch

    img0, img1, v0, v1, H = small_pair
    res = _centre_matches(H, np.random.default_rng(6))
    out, info = fine_rematch(img0, img1, ("optical", "optical"), v0, v1, res)
    assert (FINE_TEMPLATE, FINE_STEP, FINE_RADIUS) == (32, 8, 4)
    assert info["fine"] is True and out.extras["fine"] is True and info["fine_added"] > 2 * len(res)
    ce = lambda r: corner_error(estimate_homography(r.keypoints0, r.keypoints1, "magsac", 3.0)[0], H, (192, 192))  # noqa: E731
    assert ce(out) < min(0.6, ce(res) / 3), (ce(out), ce(res))
    k1 = out.keypoints1
    assert k1.min(0).max() < 20 and k1.max(0).min() > 171, (k1.min(0), k1.max(0))
    err = np.linalg.norm(apply_h(H, out.keypoints0) - out.keypoints1, axis=1)
    fine = err[len(res):] if len(out) > len(res) else err
    assert np.median(fine) < 0.25
    # keep_input=False: the fine matches alone (none of the input's noisy keypoints)
    alone, _ = fine_rematch(img0, img1, ("optical", "optical"), v0, v1, res, keep_input=False)
    assert not np.isin(alone.keypoints1[:, 0], res.keypoints1[:, 0]).any()
    assert ce(alone) < 0.6


def test_fine_rematch_needs_a_model(small_pair):
    """Too few matches, or none on one homography: the input comes back unchanged, and why."""
    from ufm_coreg.matching.guided import fine_rematch

    img0, img1, v0, v1, _ = small_pair
    rng = np.random.default_rng(8)
    few = MatchResult(rng.uniform(0, 192, (5, 2)), rng.uniform(0, 192, (5, 2)), np.ones(5))
    out, info = fine_rematch(img0, img1, ("optical", "optical"), v0, v1, few)
    assert out is few and info == {"fine": False, "fine_reason": "too few matches for a model"}
    scattered = MatchResult(rng.uniform(0, 192, (40, 2)), rng.uniform(0, 192, (40, 2)), np.ones(40))
    out, info = fine_rematch(img0, img1, ("optical", "optical"), v0, v1, scattered)
    assert out is scattered and info["fine"] is False and "no model" in info["fine_reason"]


def test_the_ufm_matcher_runs_the_fine_pass_on_pairs_but_not_the_engines_tiles():
    """fine_template is 32 in the pair preset, None in the scene preset (None or "none" turns it off),
    and a bad setting is a one-line ConfigError naming it."""
    from ufm_coreg.errors import ConfigError
    from ufm_coreg.matching.ufm import PRESETS, Matcher
    from ufm_coreg.model import UFM, UFMConfig

    model = UFM(UFMConfig.preset("tiny"))
    m = Matcher(model, device="cpu")
    assert (m.preset.fine_template, m.preset.fine_step, m.preset.fine_radius) == (32, 8, 4)
    assert "fine_template=32, fine_step=8, fine_radius=4" in repr(m)
    assert replace(PRESETS["pair"], fine_template=None).fine_template is None
    assert replace(PRESETS["pair"], fine_template="none").fine_template is None
    assert PRESETS["scene"].fine_template is None
    with pytest.raises(ConfigError, match="template_size must be an even number"):
        replace(PRESETS["pair"], fine_template=31)
    with pytest.raises(ConfigError, match="search_radius must be"):
        replace(PRESETS["pair"], fine_radius=1)


def test_the_engines_tiles_are_not_cut_to_their_valid_areas():
    """Scene tiles share the reference grid: the scene preset turns crop_to_valid off, and the
    engine's tile options carry it (a pair-level Matcher keeps the default, on)."""
    from ufm_coreg.errors import ConfigError
    from ufm_coreg.matching.presets import CROP_MARGIN
    from ufm_coreg.matching.registry import scene_tile_options
    from ufm_coreg.matching.ufm import PRESETS, Matcher
    from ufm_coreg.model import UFM, UFMConfig

    assert PRESETS["scene"].crop_to_valid is False
    assert scene_tile_options("ufm", {}, 4, 512, 1000)["preset"].crop_to_valid is False
    model = UFM(UFMConfig.preset("tiny"))
    m = Matcher(model, device="cpu")
    assert m.preset.crop_to_valid and m.preset.crop_margin == CROP_MARGIN == 24 and m.preset.common_scale
    assert not Matcher(model, device="cpu", preset="scene").preset.crop_to_valid
    with pytest.raises(ConfigError, match="crop_margin must be a whole number"):
        replace(PRESETS["pair"], crop_margin=-1)
    with pytest.raises(ConfigError, match="crop_margin must be a whole number"):
        replace(PRESETS["pair"], crop_margin="wide")
