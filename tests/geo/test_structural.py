"""StructuralMatcher (CFOG template matching): conventions, robustness to contrast and speckle, and
SAR ↔ optical accuracy on the real Sentinel-1/Sentinel-2 pairs of the shared data.

The real-data checks apply a known sub-pixel shift to the S1 VV band and compare the recovered
displacement with the one measured on the unshifted pair: the chip's own S1/S2 offset (a few tenths
of a pixel, the same for every applied shift) belongs to the data, the change must be the shift.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from _warps import fourier_shift
from ufm_coreg.errors import ConfigError
from ufm_coreg.matching.base import BaseMatcher
from ufm_coreg.matching.classical import ClassicalMatcher
from ufm_coreg.matching.registry import get_matcher
from ufm_coreg.matching.structural import StructuralMatcher, cfog_features


def _texture(h=320, w=320, seed=0, sigma=2.5):
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), sigma)
    return (img - img.min()) / (img.max() - img.min())


def _s1s2(root: Path, which: str):
    """(VV in dB, S2 red) of a same-grid Sentinel-1/Sentinel-2 pair of the shared data."""
    import rasterio

    if which == "sen1floods11":
        s1 = root / "s1s2/sen1floods11/S1/Spain_7370579_S1Hand.tif"
        s2, band = root / "s1s2/sen1floods11/S2/Spain_7370579_S2Hand.tif", 4
    else:
        s1 = root / "more/gefolki_onera_eval/S1S2/S1_patch11_sar.tif"
        s2, band = root / "more/gefolki_onera_eval/S1S2/S2_patch11_opt.tif", 1
    with rasterio.open(s1) as src:
        vv = src.read(1).astype(np.float32)
    with rasterio.open(s2) as src:
        red = src.read(band).astype(np.float32)
    vv[~np.isfinite(vv)] = float(np.nanmedian(vv))
    return vv, red


def _shift(img, d):
    """``img`` sampled at ``p - d`` (content displaced by +d), Lanczos, reflected borders."""
    import cv2

    h, w = img.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(img, gx - np.float32(d[0]), gy - np.float32(d[1]), cv2.INTER_LANCZOS4,
                     borderMode=cv2.BORDER_REFLECT)


def test_protocol_registry_and_config_errors():
    m = StructuralMatcher()
    assert isinstance(m, BaseMatcher) and m.name == "structural"
    assert isinstance(get_matcher("structural", max_shift=24), StructuralMatcher)
    assert get_matcher("structural", max_shift=24).max_shift == 24
    for kw, word in ((dict(template_size=33), "template_size"), (dict(max_shift=-1), "max_shift"),
                     (dict(search_radius=1), "search_radius"), (dict(orientations=2), "orientations"),
                     (dict(sigma=-1), "sigma"), (dict(step=-3), "step")):
        with pytest.raises(ConfigError, match=word):
            StructuralMatcher(**kw)
    with pytest.raises(ValueError, match="same size"):
        m.match(np.zeros((200, 200)), np.zeros((200, 210)))


def test_features_are_unit_length_and_sign_invariant():
    img = _texture()
    f = cfog_features(img)
    assert f.shape == (9,) + img.shape and f.dtype == np.float32
    norm = np.sqrt((f**2).sum(0))
    assert np.median(norm) > 0.95 and norm.max() <= 1.0 + 1e-5
    # a contrast inversion changes nothing (unsigned orientations); an affine change of grey values neither
    assert np.abs(cfog_features(1.0 - img) - f).max() < 1e-4
    assert np.abs(cfog_features(3.0 * img + 7.0) - f).max() < 1e-4
    # features are zero near invalid pixels, so the fill value cannot matter
    valid = np.ones(img.shape, bool)
    valid[100:140, 100:140] = False
    a, b = img.copy(), img.copy()
    a[~valid], b[~valid] = 0.0, 50.0
    fa, fb = cfog_features(a, valid), cfog_features(b, valid)
    assert (fa[:, 100:140, 100:140] == 0).all()
    assert np.abs(fa - fb).max() < 1e-3


def test_shift_recovered_across_inverted_contrast_and_speckle():
    ref = _texture()
    d = np.array([2.37, -1.61])
    rng = np.random.default_rng(1)
    # the moving image: inverted, squared contrast, multiplicative speckle (gamma, 4 looks) in dB
    sar = fourier_shift((1.0 - ref) ** 2 + 0.05, d) * rng.gamma(4.0, 0.25, ref.shape)
    sar_db = 10 * np.log10(np.maximum(sar, 1e-4))
    r = StructuralMatcher().match(sar_db, ref, ("sar", "optical"))
    assert len(r) >= 30
    err = np.hypot(*(r.keypoints0 - r.keypoints1 - d).T)
    conf = r.confidence >= 0.2
    assert conf.sum() >= 20
    assert np.median(err[conf]) < 0.25, np.median(err[conf])
    assert (err[conf] < 1.0).mean() >= 0.9
    assert ((r.confidence >= 0) & (r.confidence <= 1)).all() and (r.sigma2 > 0).all()
    assert r.extras["global_method"] == "template vote"
    # a 3-band reference (an RGB composite) is averaged to one band, as for every matcher
    rgb = np.stack([ref, 0.8 * ref + 0.1, ref ** 1.2], axis=2)
    r3 = StructuralMatcher().match(sar_db, rgb, ("sar", "optical"))
    err3 = np.hypot(*(r3.keypoints0 - r3.keypoints1 - d).T)
    assert len(r3) >= 30 and np.median(err3[r3.confidence >= 0.2]) < 0.25


def test_large_shift_found_by_the_template_vote_and_masks_respected():
    ref = _texture(384, 384, seed=3)
    d = np.array([-13.3, 11.6])  # beyond the local search radius (8), within max_shift (16)
    mov = fourier_shift(ref, d)
    mask = np.ones(ref.shape, bool)
    mask[:, 250:] = False  # the right part of the moving tile is invalid
    mov[~mask] = np.nan
    r = StructuralMatcher().match(mov, ref, ("optical", "optical"), None, None)
    assert r.extras["global_shift"] == pytest.approx(list(np.rint(d)), abs=1)
    err = np.hypot(*(r.keypoints0 - r.keypoints1 - d).T)
    assert len(r) >= 10 and np.median(err) < 0.1
    assert (r.keypoints0[:, 0] < 250).all()  # no keypoint on an invalid moving pixel


def test_unrelated_tiles_give_few_confident_matches(shared_data):
    vv, _ = _s1s2(shared_data, "sen1floods11")
    _, red = _s1s2(shared_data, "gefolki")  # another place
    n = min(red.shape[0], vv.shape[0])
    r = StructuralMatcher().match(vv[:n, :n], red[:n, :n], ("sar", "optical"))
    related = StructuralMatcher().match(_s1s2(shared_data, "sen1floods11")[0][:n, :n],
                                        _s1s2(shared_data, "sen1floods11")[1][:n, :n], ("sar", "optical"))
    assert r.extras["n_patches"] >= 50
    assert (r.confidence >= 0.2).sum() <= 0.1 * r.extras["n_patches"]
    assert (related.confidence >= 0.2).sum() >= 0.8 * related.extras["n_patches"]


@pytest.mark.parametrize("which,min_share", [("sen1floods11", 0.9), ("gefolki", 0.8)])
def test_real_s1_to_s2_subpixel_shift(shared_data, which, min_share):
    vv, red = _s1s2(shared_data, which)
    m = StructuralMatcher()
    base = m.match(vv, red, ("sar", "optical"))
    offset = np.median(base.keypoints0 - base.keypoints1, axis=0)  # the pair's own S1/S2 offset
    assert np.hypot(*offset) < 1.0  # the data's provenance: co-registered within 1 px
    d = np.array([3.37, -2.61])
    r = m.match(_shift(vv, d), red, ("sar", "optical"))
    disp = r.keypoints0 - r.keypoints1
    assert np.abs(np.median(disp, axis=0) - (d + offset)).max() < 0.1
    dev = np.hypot(*(disp - d - offset).T)
    assert np.median(dev) < 0.6 and (dev < 1.0).mean() >= min_share
    # what the structural matcher is for: the gradient phase correlation is far less reliable here
    c = ClassicalMatcher().match(_shift(vv, d), red, ("sar", "optical"))
    c_dev = np.hypot(*(c.keypoints0 - c.keypoints1 - d - offset).T)
    assert (dev < 1.0).sum() >= 2 * (c_dev < 1.0).sum()


def _bench_e2e():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_e2e_s1s2.py"
    spec = importlib.util.spec_from_file_location("bench_e2e_s1s2", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_e2e_s1s2"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_engine_default_and_structural_align_s1_to_s2_within_a_pixel(shared_data, tmp_path):
    """Issue #5's end-to-end case (shift + affine + mild polynomial, 4.35 px RMSE before) through the
    engine: with default settings ``auto`` picks UFM with the shipped default weights for SAR ->
    optical (the network's matches guide the structural matcher's CFOG templates (64 px), which the
    spatial CV leaves out), and so does ``--matcher structural``: both within 1 px at 81 check points,
    where the classical matcher is refused (the chip's own S1/S2 offset of ~0.8 px is part of the
    error)."""
    from ufm_coreg import coregister
    from ufm_coreg.errors import CoregistrationError

    bench = _bench_e2e()
    mov, ref, S, w, h = bench.make_case(Path(shared_data), tmp_path)
    res = coregister(mov, ref, tmp_path / "aligned.tif")
    assert res.report["matcher"]["name"] == "ufm" and "cross-modal pair (sar-optical)" in res.report["matcher"]["reason"]
    assert res.status in ("aligned", "aligned-with-warnings") and (tmp_path / "aligned.tif").exists()
    rmse, _ = bench.check_rmse(S, res.transform, w, h)
    assert rmse < 1.0, rmse
    assert res.report["gcps"]["n_final"] >= 60
    assert res.report["fit"]["cv"]["matcher_support_px"] == 64
    st = coregister(mov, ref, tmp_path / "structural.tif", {"matcher": "structural"})
    assert st.status == "aligned"
    rmse, _ = bench.check_rmse(S, st.transform, w, h)
    assert rmse < 1.0, rmse
    assert st.report["gcps"]["n_final"] >= 60
    cv = st.report["fit"]["cv"]
    assert cv["matcher_support_px"] == 96 and cv["buffer_px"] >= 64
    with pytest.raises(CoregistrationError):
        coregister(mov, ref, tmp_path / "classical.tif", {"matcher": "classical"})
    assert not (tmp_path / "classical.tif").exists()


def test_zero_max_shift_searches_around_zero_and_features_entry_point_agrees():
    """``max_shift=0`` (tiles already aligned, as guided re-matching gives them): no global estimate,
    the local search around zero finds a small shift; :meth:`match_features` with the matcher's own
    :meth:`features` gives exactly what :meth:`match` gives."""
    ref = _texture(256, 256, seed=5)
    d = np.array([2.6, -3.3])
    mov = fourier_shift(ref, d)
    sm = StructuralMatcher(template_size=64, step=24, max_shift=0)
    r = sm.match(mov, ref, ("optical", "optical"))
    assert r.extras["global_method"] == "none" and r.extras["global_shift"] == [0.0, 0.0]
    err = np.hypot(*(r.keypoints0 - r.keypoints1 - d).T)
    assert len(r) >= 40 and np.median(err) < 0.1, (len(r), np.median(err))
    v = np.ones(ref.shape, bool)
    rf = sm.match_features(sm.features(mov, "optical", v), sm.features(ref, "optical", v), v, v)
    assert np.array_equal(rf.keypoints0, r.keypoints0) and np.array_equal(rf.confidence, r.confidence)
    # beyond the search radius around zero there is nothing to find
    far = StructuralMatcher(template_size=64, step=24, max_shift=0).match(fourier_shift(ref, (12.4, 0.0)), ref)
    assert not (np.hypot(*(far.keypoints0 - far.keypoints1 - (12.4, 0.0)).T) < 1.0).any()


def _cloudy_pair(d_ground, d_clouds, seed=5, n=384):
    """(thermal-like moving, reflective reference, the reference's cloud mask): ground texture whose
    moving copy is inverted and displaced by ``d_ground``; a field of clouds, bright with sharp
    edges on the reference and cold on the moving image, displaced by ``d_clouds`` there."""
    import cv2

    rng = np.random.default_rng(seed)
    ground = _texture(n, n, seed=seed)
    blobs = np.zeros((n, n), np.float32)
    for _ in range(120):
        cx, cy = rng.uniform(0, n, 2)
        cv2.circle(blobs, (int(cx), int(cy)), int(rng.uniform(6, 16)), 1.0, -1)
    clouds = cv2.GaussianBlur(blobs, (0, 0), 1.0)
    ref = 0.1 * ground + 1.5 * clouds
    mov = 0.1 * (1.0 - fourier_shift(ground, d_ground)) - 1.5 * _shift(clouds, d_clouds)
    return mov.astype(np.float32), ref.astype(np.float32), clouds > 0.5


def test_screened_correlation_follows_the_ground_not_the_masked_clouds():
    """Clouds bright on the reference and cold on the moving image, displaced differently from the
    ground: masked out of the reference (the features computed first, then zeroed: the mask's
    outline is no structure), the windows find the ground's displacement; without the mask they
    follow the clouds."""
    from ufm_coreg.matching.structural import screened_correlation

    d_ground, d_clouds = np.array([2.37, -1.61]), np.array([-4.0, 9.0])
    mov, ref, cloud = _cloudy_pair(d_ground, d_clouds)
    ok = np.ones(ref.shape, bool)
    r = screened_correlation(mov, ref, ("thermal", "optical"), ok, ok, None, ~cloud)
    conf = r.confidence >= 0.2
    err = np.hypot(*(r.keypoints0 - r.keypoints1 - d_ground).T)
    assert conf.sum() >= 10 and np.median(err[conf]) < 0.3, (conf.sum(), np.median(err[conf]))
    assert r.extras["matcher"] == "screened correlation" and r.extras["support_px"] == 96
    assert np.hypot(*(np.asarray(r.extras["global_shift"]) - d_ground)) < 1.0
    assert ((r.confidence > 0) & (r.confidence <= 1)).all() and (r.sigma2 > 0).all()
    # the keypoints measure where the windows are clear: none inside the (grown) clouds' mask centre
    assert not cloud[np.rint(r.keypoints1[:, 1]).astype(int), np.rint(r.keypoints1[:, 0]).astype(int)].all()
    blind = screened_correlation(mov, ref, ("thermal", "optical"), ok, ok, None, None)
    assert np.hypot(*(np.asarray(blind.extras["global_shift"]) - d_clouds)) < 1.5
    # aligned already (tile_shift 0): the windows search around zero, and find the ground there too
    near = screened_correlation(fourier_shift(mov, -np.rint(d_ground)), ref, ("thermal", "optical"), ok, ok, None,
                                ~cloud, tile_shift=0.0)
    e0 = np.hypot(*(near.keypoints0 - near.keypoints1 - (d_ground - np.rint(d_ground))).T)
    assert np.median(e0[near.confidence >= 0.2]) < 0.3


def test_box_surfaces_do_not_depend_on_the_thread_count(monkeypatch):
    """The box search's displacements run on several threads; each is computed alone, so the NCC
    surfaces are bit for bit those of one thread, and those of the per-template FFT search to float
    rounding."""
    import ufm_coreg.matching.structural as S

    f0 = S.cfog_features(_texture(160, 160, seed=2))
    f1 = S.cfog_features(fourier_shift(_texture(160, 160, seed=2), (1.6, -2.3)))
    t, r = 32, 5
    space = S._SearchSpace(f0, r, t)
    ys, xs = (a.ravel() for a in np.meshgrid(np.arange(8, 120, 12), np.arange(8, 120, 12), indexing="ij"))
    out = {}
    for n in (1, 2, 3):
        monkeypatch.setattr(S, "_thread_count", lambda n=n: n)
        out[n] = S._box_surfaces(space.f0p, space.pad, space.box_c, space.box_q, f1, ys, xs, t, r)
    assert np.array_equal(out[1], out[2]) and np.array_equal(out[1], out[3])
    disp, *_ = StructuralMatcher(template_size=t, max_shift=0, search_radius=r)._local(
        f0, f1, ys, xs, np.zeros(2, int), t, r=r, space=space)
    assert np.isfinite(out[1]).all() and out[1].shape == (len(ys), 2 * r + 1, 2 * r + 1)
    peak = np.array([np.unravel_index(int(s.argmax()), s.shape) for s in out[1]])[:, ::-1] - r
    ok = np.isfinite(disp).all(1)
    assert ok.sum() >= 0.8 * len(ys) and (np.abs(np.rint(disp[ok]) - peak[ok]) <= 1).all()
