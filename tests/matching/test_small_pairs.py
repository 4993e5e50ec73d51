"""Small pairs (``ufm.SMALL_SIDE``): the whole-image correlation hypothesis and the similarity fits.

A 120-px Sentinel-1 ↔ Sentinel-2 patch moved by up to 30 px (a quarter of the image) defeats the
network and the structural matcher's sparse templates; the masked NCC of the two images' CFOG
features over the whole pair finds the shift, and the guided pass around it the matches."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")

from _alignment import apply_h, similarity  # noqa: E402
from ufm_coreg import Matcher  # noqa: E402
from ufm_coreg.matching import ufm  # noqa: E402
from ufm_coreg.matching.presets import PRESETS  # noqa: E402
from ufm_coreg.matching.structural import cfog_features, masked_shift  # noqa: E402


def _texture(size: int, seed: int) -> np.ndarray:
    """Blurred noise with edges at several scales, in [0.05, 1] (the SAR normalisation takes dB)."""
    rng = np.random.default_rng(seed)
    a = sum(cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), s) * w
            for s, w in ((1.5, 1.0), (4.0, 3.0)))
    a = (a - a.min()) / (a.max() - a.min())
    return np.clip(a, 0.05, 1.0).astype(np.float32)


def _small_pair(H: np.ndarray, side: int = 120, seed: int = 4):
    """(moving, reference): the reference a ``side``-px texture, the moving image the same scene
    through ``H`` (moving px -> reference px) and with inverted contrast (another sensor's look;
    the CFOG channels are unsigned)."""
    big = _texture(side + 80, seed)
    T = np.array([[1, 0, -40.0], [0, 1, -40.0], [0, 0, 1]])  # the reference is the centre of ``big``
    ref = big[40:40 + side, 40:40 + side]
    # moving(p) = reference(H p) = big(T^-1 H p)
    M = np.linalg.inv(T) @ H
    mov = cv2.warpPerspective(big, M, (side, side), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    return np.clip(1.05 - mov, 0.05, 1.0).astype(np.float32), ref


class NoUFM(torch.nn.Module):
    """A network that finds nothing on the pair: three matches that agree with no model."""

    modalities = ["optical", "sar"]

    def match(self, img0, img1, modalities, mask0, mask1, threshold=None, max_matches=None):
        b = img0.shape[0]
        k0 = torch.tensor([[20.0, 30.0], [70.0, 40.0], [50.0, 90.0]]).repeat(b, 1)
        k1 = torch.tensor([[90.0, 10.0], [15.0, 80.0], [60.0, 25.0]]).repeat(b, 1)
        return {"kpts0": k0, "kpts1": k1, "conf": torch.full((3 * b,), 0.5), "sigma2": torch.ones(3 * b),
                "b_ids": torch.arange(b).repeat_interleave(3)}


def _corner_error(res, H: np.ndarray, side: int) -> float:
    from ufm_coreg.geo.homography import estimate_homography

    Hf, _ = estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)
    assert Hf is not None, res.extras
    c = np.array([[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]], np.float64)
    return float(np.linalg.norm(apply_h(Hf, c) - apply_h(H, c), axis=1).mean())


def test_masked_shift_finds_a_quarter_image_shift_to_a_tenth_of_a_pixel():
    """Two 120-px crops of one texture, 21.4 px and 13.7 px apart: the masked NCC over the overlap
    peaks at the shift (to < 0.1 px); a search narrower than the shift cannot reach it."""
    big = _texture(240, 1)
    d = np.array([21.4, -13.7])  # moving(p + d) = reference(p)
    ref = big[60:180, 60:180]
    M = np.float32([[1, 0, 60 - d[0]], [0, 1, 60 - d[1]]])  # moving(q) = big(q + 60 - d)
    mov = cv2.warpAffine(big, M, (120, 120), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    v = np.ones((120, 120), bool)
    f0, f1 = cfog_features(mov, v), cfog_features(ref, v)
    found, ncc, distinct = masked_shift(f0, f1, 32)
    assert np.abs(found - d).max() < 0.1, found
    assert ncc > 0.8 and distinct > 0.3
    near, _, _ = masked_shift(f0, f1, 8)
    assert np.abs(near - d).max() > 5
    # the search can be centred elsewhere; an overlap below ``min_overlap`` is not considered
    centred, _, _ = masked_shift(f0, f1, 4, centre=(20, -12))
    assert np.abs(centred - d).max() < 0.1
    none, ncc0, _ = masked_shift(f0, f1, 32, min_overlap=1.01)
    assert np.isnan(none).all() and ncc0 == 0.0


def test_correlation_hypothesis_recovers_a_small_sar_pair_moved_by_a_quarter_of_it():
    """A 120-px SAR ↔ optical pair moved by a 3° rotation, 3 % scale and a (24, -18) px shift, and a
    network that finds nothing: the correlation hypothesis's set wins and its homography is within
    1 px of the truth at the corners; without it (``SMALL_SIDE = 0``), or on an optical ↔ NIR pair
    (outside the structural hypothesis's scope), nothing is found."""
    side = 120
    H = similarity(3.0, 1.03, 24.0, -18.0, (side - 1) / 2)
    mov, ref = _small_pair(H, side)
    m = Matcher(NoUFM(), device="cpu", preset=replace(PRESETS["pair"], refine=None))
    res = m.match(mov, ref, ("sar", "optical"))
    assert res.extras["hypothesis"] == "correlation", res.extras
    sup = res.extras["hypothesis_support"]
    assert sup["correlation"] >= 20 and sup["network"] == 0 and sup["structural"] < sup["correlation"]
    info = res.extras["correlation"]
    centre = np.array([(side - 1) / 2] * 2)
    truth = centre - apply_h(H, centre[None])[0]  # the moving image's displacement at the centre
    assert np.abs(np.array(info["shift"]) - truth).max() < 3.0, (info, truth)
    assert _corner_error(res, H, side) < 1.0
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ufm, "SMALL_SIDE", 0)
        assert len(m.match(mov, ref, ("sar", "optical"))) < 8
    # a cross-modal pair without SAR is outside the structural hypothesis's scope ("sar") and not
    # rechecked (one-modality pairs only): no correlation either
    nir = m.match(mov, ref, ("nir", "optical"))
    assert "correlation" not in nir.extras.get("hypothesis_support", {}) and len(nir) < 8
    # a one-modality pair that the recheck does not confirm runs every hypothesis, this one too
    assert m.match(mov, ref, ("optical", "optical")).extras["hypothesis"] == "correlation"


def test_the_correlation_hypothesis_and_similarity_fits_are_for_small_pairs_only(monkeypatch):
    """A pair above ``SMALL_SIDE`` runs no correlation hypothesis; with ``SMALL_SIDE`` raised to
    its side, the same pair does. The scene preset has it off (it runs no structural hypothesis)."""
    side = 200
    H = similarity(2.0, 1.0, 12.0, 9.0, (side - 1) / 2)
    mov, ref = _small_pair(H, side, seed=6)
    res = Matcher(NoUFM(), device="cpu", preset=replace(PRESETS["pair"], refine=None)).match(mov, ref, ("sar", "optical"))
    assert "correlation" not in res.extras["hypothesis_support"]
    monkeypatch.setattr(ufm, "SMALL_SIDE", 200)
    res = Matcher(NoUFM(), device="cpu", preset=replace(PRESETS["pair"], refine=None)).match(mov, ref, ("sar", "optical"))
    assert res.extras["hypothesis"] == "correlation" and _corner_error(res, H, side) < 1.0
    assert PRESETS["scene"].structural_hypothesis is None  # the scene tiles run no hypothesis


def test_a_correlation_peak_that_does_not_stand_out_gives_no_candidate():
    """Vertical stripes every 12 px: their whole-image correlation peaks as high a period away and
    anywhere along them (distinctiveness about 0), so the correlation hypothesis gives no set; the
    textured pair's peak stands out and gives one."""
    side = 120
    y, x = np.mgrid[0:side, 0:side].astype(np.float32)
    grating = (0.5 + 0.4 * np.sin(2 * np.pi * x / 12.0)).astype(np.float32)
    m = Matcher(NoUFM(), device="cpu", preset=replace(PRESETS["pair"], refine=None))
    mods = ("sar", "optical")

    def correlation(mov, ref):
        prepared = m._prepare((mov, ref), mods, (None, None), m.max_side, ((0, 0), (0, 0)))
        return m._correlation((mov, ref), mods, prepared)

    flat = correlation(np.roll(grating, 5, axis=1), grating)
    assert len(flat) == 0 and flat.extras["reason"] == "no displacement stands out", flat.extras
    assert flat.extras["correlation"]["distinctiveness"] < ufm.CORRELATION_MIN_DISTINCTIVENESS
    mov, ref = _small_pair(similarity(1.0, 1.0, 10.0, 6.0, (side - 1) / 2), side)
    found = correlation(mov, ref)
    assert len(found) >= 20 and found.extras["correlation"]["distinctiveness"] > 0.3


def test_small_fits_are_similarities():
    """On a small pair the cascade fits similarities (verification, the fine pass, the correlation
    candidate's guided pass), on a larger one homographies. A set that follows a homography with a
    perspective pull (0-6 px across the image): verified against its own homography it keeps every
    match, against its own similarity only the ones within 2 px of one."""
    from ufm_coreg.geo.homography import estimate_homography
    from ufm_coreg.matching.base import MatchResult
    from ufm_coreg.matching.guided import verify_matches

    m = Matcher(NoUFM(), device="cpu")
    assert m._model((np.zeros((120, 100)), np.zeros((110, 120)))) == "similarity"
    assert m._model((np.zeros((120, 100)), np.zeros((256, 256)))) == "homography"
    rng = np.random.default_rng(2)
    k0 = rng.uniform(0, 120, (80, 2))
    H = np.array([[1.0, 0.0, 5.0], [0.0, 1.0, -3.0], [4e-4, 3e-4, 1.0]])
    k1 = apply_h(H, k0)
    res = MatchResult(k0, k1, np.ones(80), None, {})
    assert len(verify_matches(res, 2.0, model="homography")) == 80
    sim = verify_matches(res, 2.0, model="similarity")
    assert sim.extras["verified"] and 8 <= len(sim) < 80
    S, _ = estimate_homography(sim.keypoints0, sim.keypoints1, "lsq", model="similarity")
    assert np.linalg.norm(apply_h(S, sim.keypoints0) - sim.keypoints1, axis=1).max() < 2.5


@pytest.mark.parametrize("pid", ["S1A_IW_GRDH_1SDV_20170925T043256_35VPK_69_24"])
def test_real_bigearthnet_patch_of_the_scene_disjoint_split_is_found(shared_data, pid):
    """The scene-disjoint BigEarthNet pair 35VPK 69_24 (120-px Sentinel-2 red ↔ Sentinel-1 VV, moved by
    a (-21.5, -9.8) px similarity): the matcher's homography is within 10 px at the corners (3.0 px
    measured; the patch's own S1/S2 offset is about 2.3 px), the correlation hypothesis's set wins."""
    from ufm_coreg.eval.pairs import scene_disjoint_pairs
    from ufm_coreg.geo.homography import estimate_homography
    from ufm_coreg.model.weights import default_weights_available

    if not default_weights_available():
        pytest.skip("the default UFM weights are not installed")
    specs = [s for s in scene_disjoint_pairs(shared_data, categories=["S1-S2 (BigEarthNet)"]) if s.id == pid]
    if not specs:
        pytest.skip(f"the BigEarthNet patch {pid} is not in the shared data")
    p = specs[0].load()
    res = Matcher.from_pretrained(device="cpu", threads=1).match(p.image0, p.image1, p.modalities, p.mask0, p.mask1)
    assert res.extras["hypothesis"] == "correlation", res.extras
    Hf, _ = estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)
    h, w = p.image1.shape[:2]
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    err = float(np.linalg.norm(apply_h(Hf, c) - apply_h(p.H_gt, c), axis=1).mean())
    assert err < 10.0, err
