"""The public Matcher: preprocessing, coordinate mapping back to input pixels, masks, batching."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ufm_coreg import Matcher  # noqa: E402
from ufm_coreg.matching.base import BaseMatcher, MatchResult  # noqa: E402
from ufm_coreg.matching.ufm import PRESETS, prepare_image, to_input_pixels  # noqa: E402
from ufm_coreg.model import UFM, UFMConfig  # noqa: E402


def pair(**fields):
    """The ``"pair"`` preset (the matcher's default) with ``fields`` changed."""
    return replace(PRESETS["pair"], **fields)


def test_to_input_pixels_known_scales():
    # identity
    k = np.array([[0.0, 0.0], [10.25, 3.5]])
    np.testing.assert_allclose(to_input_pixels(k, (1.0, 1.0)), k)
    # half size: network pixel 0 covers input pixels 0 and 1 (centre 0.5); pixel 2 covers 4, 5
    np.testing.assert_allclose(to_input_pixels([[0.0, 2.0]], (0.5, 0.5)), [[0.5, 4.5]])
    # anisotropic scale (x 0.25, y 0.5)
    np.testing.assert_allclose(to_input_pixels([[1.0, 1.0]], (0.25, 0.5)), [[5.5, 2.5]])


def test_prepare_image_pad_resize_masks():
    img = np.arange(100 * 60, dtype=np.uint16).reshape(100, 60)
    p = prepare_image(img, "optical")
    assert p.image.shape == (104, 64) and p.scale == (1.0, 1.0) and p.size == (100, 60)
    assert p.image.dtype == np.float32 and 0.0 <= p.image.min() and p.image.max() <= 1.0
    assert np.all(p.image[100:] == 0) and np.all(p.image[:, 60:] == 0)
    # 100 rows = 12.5 cells: the last cell row is half padding -> still valid (>= half valid); so is the
    # last cell column (60 - 56 = 4 of 8); the corner cell is only a quarter valid -> invalid
    assert p.cells.shape == (13, 8) and p.cells.sum() == 13 * 8 - 1 and not p.cells[12, 7]
    p3 = prepare_image(img[:99], "optical")  # 99 = 12*8 + 3
    assert p3.cells.shape == (13, 8) and not p3.cells[12].any() and p3.cells[:12, :7].all()
    # resize to max side 50 -> 50 x 30, scale 0.5
    pr = prepare_image(img, "optical", max_side=50)
    assert pr.scale == (0.5, 0.5) and pr.image.shape == (56, 32)
    # NaN and masks -> invalid pixels and cells
    f = np.random.default_rng(0).random((64, 64)).astype(np.float32)
    f[:16, :16] = np.nan
    mask = np.ones((64, 64), bool)
    mask[:, 48:] = False
    pm = prepare_image(f, "sar", mask)
    assert not pm.valid[:16, :16].any() and not pm.valid[:, 48:].any() and pm.valid[20:, 20:40].all()
    assert not pm.cells[:2, :2].any() and not pm.cells[:, 6:].any() and pm.cells[3:, 2:6].all()
    assert np.isfinite(pm.image).all()


class FakeUFM(torch.nn.Module):
    """Returns fixed network-pixel keypoints, to check the Matcher's plumbing exactly."""

    modalities = ["optical", "sar"]

    def __init__(self):
        super().__init__()
        self.calls = []

    def match(self, img0, img1, modalities, mask0, mask1, threshold=None, max_matches=None):
        self.calls.append((tuple(img0.shape), tuple(img1.shape), list(modalities)))
        b = img0.shape[0]
        k0 = torch.tensor([[3.5, 3.5], [11.5, 19.5], [0.0, 0.0]]).repeat(b, 1)
        k1 = k0 + torch.tensor([1.0, -2.0])
        ids = torch.arange(b).repeat_interleave(3)
        return {"kpts0": k0, "kpts1": k1, "conf": torch.full((3 * b,), 0.5), "sigma2": torch.ones(3 * b), "b_ids": ids}


def test_matcher_maps_network_pixels_back_with_resize():
    fake = FakeUFM()
    m = Matcher(fake, preset=pair(refine=None, common_scale=False), device="cpu", max_side=32)
    img0 = np.random.default_rng(1).random((64, 48))  # -> 32 x 24 (scale 0.5)
    img1 = np.random.default_rng(2).random((32, 32))  # unchanged
    r = m.match(img0, img1, ("optical", "sar"))
    assert fake.calls[0][:2] == ((1, 1, 32, 24), (1, 1, 32, 32))
    # network (3.5, 3.5) at scale 0.5 -> input (7.5, 7.5); (11.5, 19.5) -> (23.5, 39.5)
    # image1 is not resized, but (1, -2) from (0, 0) is outside image 1 and is dropped
    assert len(r) == 2
    np.testing.assert_allclose(r.keypoints0, [[7.5, 7.5], [23.5, 39.5]])
    np.testing.assert_allclose(r.keypoints1, [[4.5, 1.5], [12.5, 17.5]])
    np.testing.assert_allclose(r.sigma2, [1.0, 1.0])
    assert isinstance(r, MatchResult) and isinstance(m, BaseMatcher) and m.name == "ufm"


def test_matcher_common_scale_shrinks_both_images_by_one_factor():
    fake = FakeUFM()
    m = Matcher(fake, preset=pair(refine=None, guided=False), device="cpu", max_side=32)  # common_scale=True, the default
    img0 = np.random.default_rng(1).random((64, 48))
    img1 = np.random.default_rng(2).random((32, 32))
    r = m.match(img0, img1, ("optical", "sar"))
    assert fake.calls[0][:2] == ((1, 1, 32, 24), (1, 1, 16, 16))  # both at 0.5
    # (3.5, 3.5) -> (7.5, 7.5) in both; (11.5, 19.5) + (1, -2) -> (25.5, 35.5) is outside image1
    np.testing.assert_allclose(r.keypoints0, [[7.5, 7.5]])
    np.testing.assert_allclose(r.keypoints1, [[9.5, 3.5]])


def test_matcher_crops_invalid_margins_and_moves_matches_back():
    fake = FakeUFM()
    img0 = np.random.default_rng(1).random((40, 48))
    img1 = np.full((60, 70), np.nan)
    img1[13:53, 22:70] = np.random.default_rng(2).random((40, 48))  # nodata margins top and left
    mask0 = np.ones(img0.shape, bool)
    mask0[:, 40:] = False  # a masked right margin
    r = Matcher(fake, preset=pair(refine=None, guided=False, crop_margin=0), device="cpu", max_side=None).match(
        img0, img1, ("optical", "sar"), mask0, None)
    assert fake.calls[0][:2] == ((1, 1, 40, 40), (1, 1, 40, 48))  # both cut to their valid boxes
    # (0, 0) + (1, -2) falls outside image1's valid box and is dropped
    np.testing.assert_allclose(r.keypoints0, [[3.5, 3.5], [11.5, 19.5]])
    np.testing.assert_allclose(r.keypoints1, [[26.5, 14.5], [34.5, 30.5]])
    assert r.extras["crop_offsets"] == [[0, 0], [22, 13]]
    # the default (CROP_MARGIN, 24 px) keeps margins up to 24 px: image1's 13 px at the top and
    # 22 px on the left stay, image0's 8 masked columns too; wider ones are cut off entirely
    fake.calls.clear()
    r = Matcher(fake, preset=pair(refine=None, guided=False), device="cpu", max_side=None).match(
        img0, img1, ("optical", "sar"), mask0, None)
    assert fake.calls[0][:2] == ((1, 1, 40, 48), (1, 1, 64, 72)) and "crop_offsets" not in r.extras
    wide = np.full((100, 110), np.nan)
    wide[50:90, 62:110] = img1[13:53, 22:70]  # 50 px above and 62 px left: cut; 10 px below: kept
    fake.calls.clear()
    r = Matcher(fake, preset=pair(refine=None, guided=False), device="cpu", max_side=None).match(
        img0, wide, ("optical", "sar"), None, None)
    assert fake.calls[0][1] == (1, 1, 56, 48) and r.extras["crop_offsets"] == [[0, 0], [62, 50]]  # 50 rows, padded
    np.testing.assert_allclose(r.keypoints1[0], [3.5 + 1 + 62, 3.5 - 2 + 50])
    # off: the network sees the images as given and the margins' matches are dropped
    fake.calls.clear()
    r = Matcher(fake, preset=pair(refine=None, guided=False, crop_to_valid=False), device="cpu", max_side=None).match(
        img0, img1, ("optical", "sar"), mask0, None)
    assert fake.calls[0][:2] == ((1, 1, 40, 48), (1, 1, 64, 72))
    assert len(r) == 0 and "crop_offsets" not in r.extras


def test_matcher_drops_keypoints_on_invalid_pixels_and_large_shifts():
    fake = FakeUFM()
    img = np.ones((32, 32), np.float32)
    img[3, 3] = np.nan  # keypoint0 (3.5, 3.5) rounds to pixel (4, 4); make that one invalid instead
    mask0 = np.ones((32, 32), bool)
    mask0[4, 4] = False
    r = Matcher(fake, preset=pair(refine=None), device="cpu").match(img, np.ones((32, 32)), ("optical", "sar"), mask0=mask0)
    np.testing.assert_allclose(r.keypoints0, [[11.5, 19.5]])
    r = Matcher(fake, preset=pair(refine=None), device="cpu", max_shift=2.0).match(np.ones((32, 32)), np.ones((32, 32)), ("optical", "sar"))
    assert len(r) == 0  # every displacement is sqrt(5) > 2


def test_match_batch_groups_by_size():
    fake = FakeUFM()
    m = Matcher(fake, preset=pair(refine=None), device="cpu", batch_size=8)
    a, b = np.ones((32, 32)), np.ones((40, 40))
    out = m.match_batch([(a, a), (b, b), (a, a)], ("optical", "sar"))
    assert [c[:2] for c in fake.calls] == [((2, 1, 32, 32), (2, 1, 32, 32)), ((1, 1, 40, 40), (1, 1, 40, 40))]
    assert len(out) == 3 and all(len(r) == 2 for r in out)
    empty = m.match(np.full((32, 32), np.nan), a, ("optical", "sar"))
    assert len(empty) == 0 and empty.extras["reason"] == "no valid pixels"


def test_real_tiny_model_end_to_end_deterministic():
    torch.manual_seed(0)
    m = Matcher(UFM(UFMConfig.preset("tiny", modalities=("optical", "sar"))), device="cpu", threshold=0.0, preset=pair(refine=None))
    rng = np.random.default_rng(0)
    img0 = (rng.random((70, 90, 3)) * 255).astype(np.uint8)
    img1 = rng.normal(-12, 3, (64, 64)).astype(np.float32)
    img1[:, 40:] = np.nan
    r1 = m.match(img0, img1, ("optical", "sar"))
    r2 = m.match(img0, img1, ("optical", "sar"))
    assert len(r1) > 0
    np.testing.assert_array_equal(r1.keypoints1, r2.keypoints1)
    assert np.all(r1.keypoints0 >= -0.5) and np.all(r1.keypoints0[:, 0] <= 89.5) and np.all(r1.keypoints0[:, 1] <= 69.5)
    assert np.all(np.rint(r1.keypoints1[:, 0]) < 40)  # never on the NaN half
    assert np.all((r1.confidence >= 0) & (r1.confidence <= 1)) and np.all(r1.sigma2 > 0)
    rb = m.match_batch([(img0, img1), (img0, img1)], ("optical", "sar"))
    np.testing.assert_allclose(rb[1].keypoints1, r1.keypoints1, atol=1e-4)


def test_max_matches_keeps_the_most_confident():
    from ufm_coreg.model.network import top_per_item

    b = torch.tensor([0, 0, 0, 1, 1, 0])
    c = torch.tensor([0.1, 0.9, 0.5, 0.3, 0.2, 0.5])
    assert top_per_item(b, c, 2).tolist() == [1, 2, 3, 4]  # tie 0.5: the first one wins
    assert top_per_item(b, c, 1).tolist() == [1, 3]
    torch.manual_seed(0)
    model = UFM(UFMConfig.preset("tiny", modalities=("optical",))).eval()
    x = torch.rand(2, 1, 48, 48)
    full = model.match(x, x.flip(-1), ("optical", "optical"), threshold=0.0)
    cut = model.match(x, x.flip(-1), ("optical", "optical"), threshold=0.0, max_matches=3)
    for bi in (0, 1):
        conf_all = full["conf"][full["b_ids"] == bi]
        conf_cut = cut["conf"][cut["b_ids"] == bi]
        assert len(conf_cut) == 3 and len(conf_all) > 3
        torch.testing.assert_close(torch.sort(conf_cut).values, torch.sort(conf_all).values[-3:])


def test_inference_under_deterministic_algorithms():
    torch.manual_seed(0)
    m = Matcher(UFM(UFMConfig.preset("tiny", modalities=("optical", "sar"))), device="cpu", threshold=0.0, preset=pair(refine=None))
    img = np.random.default_rng(3).random((40, 48)).astype(np.float32)
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        r1 = m.match(img, img, ("optical", "sar"))
        r2 = m.match(img, img, ("optical", "sar"))
    finally:
        torch.use_deterministic_algorithms(before)
    assert len(r1) > 0
    np.testing.assert_array_equal(r1.keypoints1, r2.keypoints1)
    np.testing.assert_array_equal(r1.confidence, r2.confidence)


def test_registry_and_config_import_without_torch():
    import subprocess
    import sys

    code = ("import sys; import ufm_coreg; from ufm_coreg.matching.registry import resolve_auto_matcher; "
            "from ufm_coreg.model.config import UFMConfig; resolve_auto_matcher(); UFMConfig.preset('paper'); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


class RoughUFM(torch.nn.Module):
    """A network that finds the right correspondences only to within ± 2 px (as UFM's fine stage
    does on SAR): moving points on a lattice, reference points = truth + a fixed error pattern."""

    modalities = ["optical", "sar"]

    def __init__(self, shift, amplitude=2.0):
        super().__init__()
        self.shift = torch.tensor(shift)
        self.amplitude = float(amplitude)

    def match(self, img0, img1, modalities, mask0, mask1, threshold=None, max_matches=None):
        ys, xs = torch.meshgrid(torch.arange(36.0, 130, 16), torch.arange(36.0, 130, 16), indexing="ij")
        k0 = torch.stack([xs.flatten(), ys.flatten()], 1)
        err = torch.stack([torch.sin(k0[:, 0]), torch.cos(k0[:, 1])], 1) * self.amplitude
        k1 = k0 - self.shift + err
        n = len(k0)
        return {"kpts0": k0, "kpts1": k1, "conf": torch.full((n,), 0.5), "sigma2": torch.ones(n),
                "b_ids": torch.zeros(n, dtype=torch.long)}


@pytest.mark.parametrize("invert", [False, True])
def test_structure_refinement_gives_sub_pixel_positions(invert):
    """refine='structure' (the default) moves rough network matches to within 0.1 px of a known
    sub-pixel shift, also when the moving image's contrast is inverted (SAR vs optical edges); the
    extras say how many were refined and the template's support; refine=None keeps the ± 2 px."""
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(3)
    ref = cv2.GaussianBlur(rng.random((168, 168)).astype(np.float32), (0, 0), 2.5)
    shift = (2.3, -1.6)  # moving = reference moved by +shift: moving(x + dx, y + dy) = ref(x, y)
    mov = cv2.warpAffine(ref, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (168, 168),
                         flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    if invert:
        mov = 1.0 - mov
    net = RoughUFM(shift)
    res = Matcher(net, device="cpu", preset=pair(guided=False)).match(mov, ref, ("sar", "optical"))
    assert res.extras["refine"] == "structure" and res.extras["support_px"] == 48
    # border matches without a full template dropped; one match per 24-px cell (half the template)
    assert res.extras["n_refined"] == len(res) >= 9
    cells = np.floor(res.keypoints1 / 24).astype(int)
    assert len({tuple(c) for c in cells}) == len(res)
    err = res.keypoints0 - res.keypoints1 - np.array(shift)
    assert np.abs(err).max() < 0.1, np.abs(err).max()
    assert np.all(res.sigma2 > 0) and np.all(res.sigma2 < 1.0)
    raw = Matcher(net, device="cpu", preset=pair(refine=None, guided=False)).match(mov, ref, ("sar", "optical"))
    raw_err = raw.keypoints0 - raw.keypoints1 - np.array(shift)
    assert np.abs(raw_err).max() > 1.5 and "refine" not in raw.extras
    with pytest.raises(Exception, match="refine must be"):
        Matcher(net, device="cpu", preset=pair(refine="phase"))


def test_guided_rematching_replaces_rough_matches_by_denser_sub_pixel_ones():
    """guided=True (the default): rough matches (± 4 px, too many off for one homography at 3 px) have
    their homography resample the moving image and the
    structural matcher's 64-px templates re-match it: denser (one per 16-px lattice node) and within
    0.6 px of the truth (median 0.08 measured, from ± 4 px); extras say that the guided set was kept and how many agreed before/after."""
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(5)
    ref = cv2.GaussianBlur(rng.random((256, 256)).astype(np.float32), (0, 0), 2.5)
    shift = (2.3, -1.6)
    mov = cv2.warpAffine(ref, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (256, 256),
                         flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    net = RoughUFM(shift, amplitude=4.0)
    plain = Matcher(net, device="cpu", preset=pair(refine=None, guided=False)).match(mov, ref, ("optical", "optical"))
    res = Matcher(net, device="cpu", preset=pair(refine=None, recheck=None)).match(mov, ref, ("optical", "optical"))
    assert res.extras["guided"] is True and res.extras["support_px"] == 64
    assert res.extras["guided_agree"] > res.extras["guided_agree_input"]
    assert len(res) > len(plain)
    err = np.abs(res.keypoints0 - res.keypoints1 - np.array(shift))
    # 16-px lattice: the templates nearest the border are the least precise (max 0.51 px measured)
    assert np.median(err) < 0.1 and np.quantile(err, 0.95) < 0.4 and err.max() < 0.6, np.quantile(err, [0.95, 1])
    # extras["support"]: the set's matches on one homography before the fine pass densified it
    from ufm_coreg.matching.ufm import _support

    nofine = Matcher(net, device="cpu", preset=pair(refine=None, recheck=None, fine_template=None)).match(mov, ref, ("optical", "optical"))
    assert "support" not in nofine.extras and "fine" not in nofine.extras
    assert res.extras["support"] == _support(nofine) > 0 and res.extras["fine_added"] > 0
    assert len(res) > res.extras["support"]
    off = Matcher(net, device="cpu", preset=pair(refine=None, guided=False))
    assert off.preset.guided is False and "guided" not in off.match(mov, ref, ("optical", "optical")).extras
    # ± 2 px network matches already agree with one homography at 3 px: left as they are
    calm = Matcher(RoughUFM(shift), device="cpu", preset=pair(refine=None, recheck=None)).match(mov, ref, ("optical", "optical"))
    assert calm.extras["guided"] is False and "already agree" in calm.extras["guided_reason"]


class WrongShiftUFM(FakeUFM):
    """A network that is confidently wrong: a lattice of matches all displaced by (30, 20) px."""

    def match(self, img0, img1, modalities, mask0, mask1, threshold=None, max_matches=None):
        b = img0.shape[0]
        g = torch.arange(40.0, 200.0, 16.0)
        k0 = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
        n = len(k0)
        return {"kpts0": k0.repeat(b, 1), "kpts1": (k0 + torch.tensor([30.0, 20.0])).repeat(b, 1),
                "conf": torch.full((n * b,), 0.5), "sigma2": torch.ones(n * b), "b_ids": torch.arange(b).repeat_interleave(n)}


def _texture_pair(shift=(6.3, -4.2), size=256):
    """The demo's terrain-like texture and the same texture displaced by ``shift`` (image1(q + shift)
    = image0(q), exact: the texture is analytic), clipped to [0.05, 1] so that the SAR normalisation
    (dB) sees no zeros."""
    from ufm_coreg.demo import DEMO_RES, texture

    X, Y = np.meshgrid(np.arange(size) * DEMO_RES, np.arange(size) * DEMO_RES)
    img0 = texture(X, Y, seed=3)
    img1 = texture(X - shift[0] * DEMO_RES, Y - shift[1] * DEMO_RES, seed=3)
    return (np.clip(img0, 0.05, 1).astype(np.float32), np.clip(img1, 0.05, 1).astype(np.float32))


def test_structural_hypothesis_rescues_a_wrong_network_on_sar_pairs_only():
    """On a SAR pair the structural matcher's guided set replaces a network that is confidently wrong
    (it has more matches on one homography); without the option, or on an optical pair, the network's
    wrong matches stay. Bad values are one-line ConfigErrors."""
    from ufm_coreg.errors import ConfigError

    img0, img1 = _texture_pair()
    shift = np.array([6.3, -4.2])
    r = Matcher(WrongShiftUFM(), preset=pair(refine=None), device="cpu").match(img0, img1, ("sar", "optical"))
    assert r.extras["hypothesis"] == "structural", r.extras
    sup = r.extras["hypothesis_support"]
    assert sup["structural"] > sup["network"] >= 50
    assert len(r) >= 50 and np.median(np.linalg.norm(r.keypoints1 - r.keypoints0 - shift, axis=1)) < 0.3
    for opts, mods in (({"structural_hypothesis": None, "scale_hypothesis": None}, ("sar", "optical")),
                       ({"recheck": None}, ("optical", "optical"))):
        r = Matcher(WrongShiftUFM(), preset=pair(refine=None, **opts), device="cpu").match(img0, img1, mods)
        assert "hypothesis" not in r.extras
        np.testing.assert_allclose(np.median(r.keypoints1 - r.keypoints0, axis=0), [30.0, 20.0], atol=0.5)
    r = Matcher(WrongShiftUFM(), preset=pair(refine=None, structural_hypothesis="always", recheck=None), device="cpu").match(
        img0, img1, ("optical", "optical"))
    assert r.extras["hypothesis"] == "structural"
    assert Matcher(WrongShiftUFM(), device="cpu", preset=pair(structural_hypothesis="none")).preset.structural_hypothesis is None
    with pytest.raises(ConfigError, match="structural_hypothesis must be 'sar', 'always' or None"):
        Matcher(WrongShiftUFM(), device="cpu", preset=pair(structural_hypothesis="yes"))
    with pytest.raises(ConfigError, match="hypothesis_max_shift must be >= 0 px"):
        Matcher(WrongShiftUFM(), device="cpu", preset=pair(hypothesis_max_shift="far"))
    # a 24-px shift: found within the default ± 32 px global search, not within ± 4 px (plus the
    # templates' ± 8 px), where the wrong network's matches stay
    far0, far1 = _texture_pair(shift=(20.0, -14.0))
    r = Matcher(WrongShiftUFM(), preset=pair(refine=None), device="cpu").match(far0, far1, ("sar", "optical"))
    assert r.extras["hypothesis"] == "structural"
    assert np.median(np.linalg.norm(r.keypoints1 - r.keypoints0 - [20.0, -14.0], axis=1)) < 0.3
    r = Matcher(WrongShiftUFM(), preset=pair(refine=None, hypothesis_max_shift=4), device="cpu").match(far0, far1, ("sar", "optical"))
    assert r.extras["hypothesis"] == "network"


class ScaleDependentUFM(FakeUFM):
    """Confidently wrong on its 256-px input (a sparse lattice displaced by (30, 20) network px), right
    on smaller inputs: there a dense lattice is displaced by the true shift at the input's scale."""

    def __init__(self, shift, full=256, wrong_from=None):
        super().__init__()
        self.shift, self.full = shift, full
        self.wrong_from = full if wrong_from is None else wrong_from  # inputs this large are wrong

    def match(self, img0, img1, modalities, mask0, mask1, threshold=None, max_matches=None):
        b, side = img0.shape[0], img0.shape[-1]
        self.calls.append(side)
        s = side / self.full
        wrong = side >= self.wrong_from
        g = torch.arange(16.0, side - 48.0, 32.0 if wrong else 8.0)  # wrong: sparser, as a real failure is
        k0 = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
        d = torch.tensor([30.0, 20.0]) if wrong else torch.tensor(self.shift) * s
        n = len(k0)
        return {"kpts0": k0.repeat(b, 1), "kpts1": (k0 + d).repeat(b, 1), "conf": torch.full((n * b,), 0.5),
                "sigma2": torch.ones(n * b), "b_ids": torch.arange(b).repeat_interleave(n)}


def test_scale_hypothesis_rescues_a_network_wrong_at_full_scale_on_sar_pairs_only():
    """On a SAR pair the network's sets at ``hypothesis_sides`` (224, 192, 160, 128 px) replace the
    full-scale one when more of one agrees with one homography; off, on optical pairs (unless
    "always") and at sides no smaller than the input they do not run. Bad values are one-line
    ConfigErrors."""
    from ufm_coreg.errors import ConfigError

    shift = np.array([6.3, -4.2])
    img0, img1 = _texture_pair(shift=tuple(shift))
    opts = dict(refine=None, structural_hypothesis=None)
    net = ScaleDependentUFM(tuple(shift))
    r = Matcher(net, device="cpu", preset=pair(**opts)).match(img0, img1, ("sar", "optical"))
    assert net.calls == [256, 224, 192, 160, 128]
    sup = r.extras["hypothesis_support"]
    assert list(sup) == ["network", "network@224", "network@192", "network@160", "network@128"], sup
    # the densest right lattice (the 8-px lattice at 224 px) has the most support
    assert r.extras["hypothesis"] == "network@224", r.extras
    assert min(sup[k] for k in sup if k != "network") > sup["network"], sup
    err = np.linalg.norm(r.keypoints1 - r.keypoints0 - shift, axis=1)
    assert len(r) >= 50 and np.median(err) < 0.3, (len(r), np.median(err))
    # off, or an optical pair: one pass, the wrong set stays
    for kw, mods in (({"scale_hypothesis": None}, ("sar", "optical")), ({"recheck": None}, ("optical", "optical"))):
        net = ScaleDependentUFM(tuple(shift))
        r = Matcher(net, device="cpu", preset=pair(**opts, **kw)).match(img0, img1, mods)
        assert net.calls == [256] and "hypothesis" not in r.extras
        assert np.median(np.linalg.norm(r.keypoints1 - r.keypoints0 - shift, axis=1)) > 10
    r = Matcher(ScaleDependentUFM(tuple(shift)), device="cpu", preset=pair(scale_hypothesis="always", recheck=None, **opts)).match(
        img0, img1, ("optical", "optical"))
    assert r.extras["hypothesis"] == "network@224"
    # sides no smaller than the input: the same network input, not run again
    net = ScaleDependentUFM(tuple(shift), full=192)
    r = Matcher(net, device="cpu", preset=pair(**opts)).match(img0[:192, :192], img1[:192, :192], ("sar", "optical"))
    assert net.calls == [192, 160, 128] and r.extras["hypothesis"] == "network@160"
    # a side above max_side: the network sees more of the image than its first pass did
    net = ScaleDependentUFM(tuple(shift), full=512)
    r = Matcher(net, device="cpu", max_side=128, preset=pair(hypothesis_sides=(256, 128), **opts)).match(img0, img1, ("sar", "optical"))
    assert net.calls == [128, 256] and list(r.extras["hypothesis_support"]) == ["network", "network@256"]
    # one side, as text (the CLI's --matcher-option hypothesis_sides=128): the name says it
    net = ScaleDependentUFM(tuple(shift))
    r = Matcher(net, device="cpu", preset=pair(hypothesis_sides="128", **opts)).match(img0, img1, ("sar", "optical"))
    assert net.calls == [256, 128] and r.extras["hypothesis"] == "network@128"
    assert Matcher(net, device="cpu", preset=pair(hypothesis_sides="200, 100")).preset.hypothesis_sides == (200, 100)
    assert Matcher(net, device="cpu", preset=pair(hypothesis_sides=None)).preset.hypothesis_sides == ()
    assert Matcher(net, device="cpu", preset=pair(scale_hypothesis="none")).preset.scale_hypothesis is None
    with pytest.raises(ConfigError, match="scale_hypothesis must be 'sar', 'always' or None"):
        Matcher(net, device="cpu", preset=pair(scale_hypothesis="yes"))
    for bad in (8, "192,x", [100.5]):
        with pytest.raises(ConfigError, match="hypothesis_sides must be whole numbers of pixels >= 16"):
            Matcher(net, device="cpu", preset=pair(hypothesis_sides=bad))


def test_recheck_searches_when_the_images_do_not_confirm_a_same_modality_pair():
    """recheck="same-modality" (the default): an optical pair whose first set the images confirm
    (local phase correlation after its homography: >= 8 windows within 3 px) is matched once; one
    they do not confirm gets the network at every recheck side (with recheck_structural the
    structural set too) and the best-supported right set; cross-modal pairs are not rechecked, and
    recheck=None turns it off. Bad values are one-line ConfigErrors."""
    from ufm_coreg.errors import ConfigError

    shift = np.array([6.3, -4.2])
    img0, img1 = _texture_pair(shift=tuple(shift), size=512)
    opts = dict(refine=None, fine_template=None)
    # right at the first pass's 384 px: confirmed, one network call, no hypothesis
    net = ScaleDependentUFM(tuple(shift), full=512)
    r = Matcher(net, device="cpu", preset=pair(**opts)).match(img0, img1, ("optical", "optical"))
    chk = r.extras["recheck"]
    assert chk["confirmed"] is True and chk["windows"] >= 8 and chk["residual_px"] < 0.5, chk
    assert net.calls == [384] and "hypothesis" not in r.extras
    # wrong at 384 px, right below it: not confirmed, every recheck side runs (512 too: the whole
    # 512-px image, wrong again), and with recheck_structural the structural matcher; a right set wins
    for structural in (False, True):
        net = ScaleDependentUFM(tuple(shift), full=512, wrong_from=384)
        r = Matcher(net, device="cpu", preset=pair(recheck_structural=structural, **opts)).match(
            img0, img1, ("optical", "optical"))
        assert r.extras["recheck"]["confirmed"] is False
        assert net.calls == [384, 224, 192, 160, 128, 512], net.calls
        sup = r.extras["hypothesis_support"]
        assert list(sup) == ["network", "network@224", "network@192", "network@160", "network@128", "network@512"
                             ] + ["structural"] * structural, sup
        assert r.extras["hypothesis"] not in ("network", "network@512") and sup[r.extras["hypothesis"]] > sup["network"]
        assert np.median(np.linalg.norm(r.keypoints1 - r.keypoints0 - shift, axis=1)) < 0.3
    # off, or a cross-modal pair (no scale hypothesis: only SAR pairs have them): the wrong set stays
    for kw, mods in (({"recheck": None}, ("optical", "optical")), ({"scale_hypothesis": None}, ("optical", "nir"))):
        net = ScaleDependentUFM(tuple(shift), full=512, wrong_from=384)
        r = Matcher(net, device="cpu", preset=pair(**opts, **kw)).match(img0, img1, mods)
        assert net.calls == [384] and "recheck" not in r.extras and "hypothesis" not in r.extras
        assert np.median(np.linalg.norm(r.keypoints1 - r.keypoints0 - shift, axis=1)) > 10
    # the sides are the user's: one side, as the CLI's --matcher-option recheck_sides=160 gives it
    net = ScaleDependentUFM(tuple(shift), full=512, wrong_from=384)
    r = Matcher(net, device="cpu", preset=pair(recheck_sides="160", structural_hypothesis=None, **opts)).match(img0, img1, ("optical", "optical"))
    assert net.calls == [384, 160] and r.extras["hypothesis"] in ("network@160", "structural")
    assert Matcher(net, device="cpu", preset=pair(recheck="none")).preset.recheck is None
    with pytest.raises(ConfigError, match="recheck must be 'same-modality' or None"):
        Matcher(net, device="cpu", preset=pair(recheck="always"))
    with pytest.raises(ConfigError, match="recheck_sides must be whole numbers of pixels >= 16"):
        Matcher(net, device="cpu", preset=pair(recheck_sides="x"))


def test_hypothesis_gate_skips_the_hypotheses_on_a_strongly_supported_first_set():
    """A SAR pair whose network is right (the templates confirm its model over most of the lattice):
    the scale and structural hypotheses do not run, the result is the first set; with the gate off
    they run and the first set still wins. A confidently wrong network is not gated (its set is not
    the guided one). Bad values are one-line ConfigErrors."""
    from ufm_coreg.errors import ConfigError

    class RightWithOutliers(ScaleDependentUFM):
        """Right at every side, a third of its matches displaced at random (so that the guided pass
        runs: a set that already agrees with one model is returned as it is)."""

        def match(self, *args, **kw):
            out = super().match(*args, **kw)
            n = len(out["kpts1"])
            bad = torch.arange(n) % 3 == 0
            noise = torch.from_numpy(np.random.default_rng(0).uniform(-40, 40, (n, 2)).astype(np.float32))
            out["kpts1"] = torch.where(bad[:, None], out["kpts1"] + noise, out["kpts1"])
            return out

    shift = np.array([6.3, -4.2])
    img0, img1 = _texture_pair(shift=tuple(shift))
    net = RightWithOutliers(tuple(shift), wrong_from=10_000)
    r = Matcher(net, preset=pair(refine=None), device="cpu").match(img0, img1, ("sar", "optical"))
    assert r.extras["guided_agree"] >= 0.25 * 256, r.extras
    assert net.calls == [256] and "hypothesis" not in r.extras, r.extras
    gate = r.extras["hypothesis_gate"]
    assert gate["skipped"] is True and gate["support_fraction"] >= 0.25, gate
    assert np.median(np.linalg.norm(r.keypoints1 - r.keypoints0 - shift, axis=1)) < 0.3
    net = RightWithOutliers(tuple(shift), wrong_from=10_000)
    r = Matcher(net, preset=pair(refine=None, hypothesis_gate=None), device="cpu").match(img0, img1, ("sar", "optical"))
    assert net.calls == [256, 224, 192, 160, 128] and "structural" in r.extras["hypothesis_support"]
    assert "hypothesis_gate" not in r.extras
    r = Matcher(WrongShiftUFM(), preset=pair(refine=None), device="cpu").match(img0, img1, ("sar", "optical"))
    assert r.extras["hypothesis"] == "structural"  # the hypotheses ran, and the structural one won
    assert Matcher(net, device="cpu", preset=pair(hypothesis_gate="none")).preset.hypothesis_gate is None
    for bad in (0, 1.5, "most"):
        with pytest.raises(ConfigError, match="hypothesis_gate must be a fraction"):
            Matcher(net, device="cpu", preset=pair(hypothesis_gate=bad))


def test_modality_traits_drive_the_engine_constants():
    """The per-modality facts live on Modality; the engine's constants are derived from them."""
    from ufm_coreg.geo import masks, quality
    from ufm_coreg.matching import registry, ufm
    from ufm_coreg.modalities import MODALITIES, modalities_with

    assert registry.REFLECTIVE_BANDS == {"optical", "nir", "swir"} == masks._AUTO_SCREEN_MODALITIES
    assert quality._OPTICAL_FAMILY == {"optical", "nir", "swir", "infrared"}
    assert masks._SCREEN_MODALITIES == {"optical", "nir", "swir", "infrared", "night"}
    assert ufm.RADAR == {"sar"}
    assert quality.systematic_floor(("infrared", "optical")) == 0.35
    assert quality.systematic_floor(("thermal", "optical")) == 0.5
    assert all(MODALITIES[m].optical_family for m in modalities_with("reflective"))
    with pytest.raises(ValueError, match="unknown modality trait"):
        modalities_with("colourful")


def test_the_cascade_is_a_named_preset():
    """The constructor takes the network's settings and a preset: ``"pair"`` (the default, the full
    cascade) or ``"scene"`` (the pair preset with the six steps the engine's tiles do without, and
    the guided pass as the tiles were measured with it: every pass, the FFT search), by name or as a
    MatcherPreset; a cascade setting is no constructor option, a bad name a one-line ConfigError."""
    import dataclasses
    import inspect

    from ufm_coreg.errors import ConfigError
    from ufm_coreg.matching.presets import MatcherPreset

    assert list(inspect.signature(Matcher).parameters) == [
        "model", "device", "max_side", "threshold", "max_matches", "max_shift", "batch_size", "amp", "threads",
        "preset"]
    assert PRESETS["pair"] == MatcherPreset()
    changed = {f.name: getattr(PRESETS["scene"], f.name) for f in dataclasses.fields(MatcherPreset)
               if getattr(PRESETS["scene"], f.name) != getattr(PRESETS["pair"], f.name)}
    assert changed == {"verify_px": None, "structural_hypothesis": None, "scale_hypothesis": None, "recheck": None,
                       "fine_template": None, "crop_to_valid": False, "guided_settle": None, "box_search": False}
    fake = FakeUFM()
    assert Matcher(fake, device="cpu").preset is PRESETS["pair"]
    assert Matcher(fake, device="cpu", preset="scene").preset is PRESETS["scene"]
    mine = pair(recheck=None, guided_step=24)
    assert Matcher(fake, device="cpu", preset=mine).preset is mine and str(mine) == "pair (guided_step=24, recheck=None)"
    assert hash(mine) == hash(pair(recheck="none", guided_step=24.0))  # normalised: one key for the engine's cache
    with pytest.raises(ConfigError, match="unknown matcher preset 'tiles'; use one of pair, scene"):
        Matcher(fake, device="cpu", preset="tiles")
    with pytest.raises(TypeError):
        Matcher(fake, device="cpu", recheck=None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["pair"].recheck = None


def test_the_engines_scene_tiles_run_the_scene_preset_at_the_plans_step():
    """``scene_tile_options``: the scene preset (or the one the options name) with the guided step
    the tile plan gives; the public options as given; other matchers' options unchanged."""
    from ufm_coreg.matching.guided import scene_guided_step
    from ufm_coreg.matching.registry import scene_tile_options

    opts = scene_tile_options("ufm", {"max_side": 256}, 64, 512, 1000)
    assert opts == {"max_side": 256, "preset": replace(PRESETS["scene"], guided_step=64)}
    assert scene_guided_step(64, 512, 1000) == 64 and scene_guided_step(1, 512, 1000) == 24
    assert scene_tile_options("ufm", {}, 1, 512, 1000)["preset"] == replace(PRESETS["scene"], guided_step=24)
    named = scene_tile_options("ufm", {"preset": "pair"}, 64, 512, 1000)["preset"]
    assert named == replace(PRESETS["pair"], guided_step=64)
    # the step follows the preset's template side
    mine = scene_tile_options("ufm", {"preset": replace(PRESETS["scene"], guided_template=32)}, 64, 512, 1000)
    assert mine["preset"].guided_step == scene_guided_step(64, 512, 1000, 32)
    assert scene_tile_options("classical", {"step": 16}, 64, 512, 1000) == {"step": 16}
