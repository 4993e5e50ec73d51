"""Pair-set construction, tested by construction with coordinate-encoded images, then on real data."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ufm_coreg.geo.homography import apply_homography
from ufm_coreg.eval.pairs import (
    EvalPair,
    border_mask,
    crop_pair,
    make_pair_set,
    pair_rng,
    random_homography,
    random_similarity,
    rewarp_to_small_similarity,
    srif_product_pairs,
    translation,
    warp_crop,
    warp_with_homography,
)


def coord_image(h, w):
    """Two float32 channels holding each pixel's own (x, y)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.dstack([x, y])


def similarity(angle_deg, scale, tx, ty):
    t = math.radians(angle_deg)
    return np.array([[scale * math.cos(t), -scale * math.sin(t), tx],
                     [scale * math.sin(t), scale * math.cos(t), ty], [0, 0, 1.0]])


def test_warp_with_homography_convention():
    src = coord_image(50, 60)
    M = translation(3.0, -2.0)  # out(q) = src(q + (3, -2))
    out, valid = warp_with_homography(src, M, (40, 40))
    assert valid[5, 5] and not valid[0, 0]  # row 0 samples src row -2: outside
    np.testing.assert_allclose(out[5, 5], [5 + 3.0, 5 - 2.0], atol=1e-4)
    assert (out[~valid] == 0).all()


def test_srif_product_rewarp_by_construction():
    """image2 = image1 warped by A; the re-warp must leave exactly S: image2'(S p) = image1(p)."""
    h1, w1 = 200, 240
    img1 = coord_image(h1, w1)
    A = similarity(40.0, 0.8, 120.0, -30.0)  # image1 px -> image2 px
    img2, valid2 = warp_with_homography(img1, np.linalg.inv(A), (260, 300))  # img2(A p) = img1(p)
    assert valid2.mean() > 0.3
    S = random_similarity(pair_rng(0, "test"), ((w1 - 1) / 2, (h1 - 1) / 2))
    out, valid = rewarp_to_small_similarity(img1[..., 0], img2, A[:2], S, mask2=valid2)
    assert out.shape[:2] == (h1, w1) and valid.mean() > 0.3
    # at every valid q the content is that of image1 at p = S^-1 q
    q = np.argwhere(valid)[:, ::-1].astype(float)  # (x, y)
    p = apply_homography(np.linalg.inv(S), q)
    err = np.abs(out[valid] - p).max()
    assert err < 0.1  # two bilinear resamplings with OpenCV's 1/32-px interpolation tables
    # the wrong composition (A·S instead of A·S⁻¹) would be far off
    wrong = apply_homography(S, q)
    assert np.abs(out[valid] - wrong).max() > 1.0


def test_random_similarity_bounds():
    for k in range(50):
        rng = pair_rng(7, k)
        S = random_similarity(rng, (100.0, 80.0), 5.0, 0.05, 30.0)
        s = math.sqrt(abs(np.linalg.det(S[:2, :2])))
        ang = math.degrees(math.atan2(S[1, 0], S[0, 0]))
        shift = apply_homography(S, [[100.0, 80.0]])[0] - [100.0, 80.0]  # the centre moves by the shift only
        assert 0.95 <= s <= 1.05 and abs(ang) <= 5.0 and np.hypot(*shift) <= 30.0 + 1e-9
    np.testing.assert_array_equal(random_similarity(pair_rng(1, "a"), (0, 0)), random_similarity(pair_rng(1, "a"), (0, 0)))
    assert not np.allclose(random_similarity(pair_rng(1, "a"), (0, 0)), random_similarity(pair_rng(1, "b"), (0, 0)))


def test_crop_pair_updates_h():
    H = similarity(3.0, 1.02, 5.0, -4.0)
    img = np.zeros((100, 120), np.uint8)
    pair = EvalPair("s", "c", "0", img, img.copy(), H, ("optical", "optical"), None, np.ones((100, 120), bool))
    c = crop_pair(pair, (10, 20, 90, 80))
    assert c.image0.shape == (60, 80) and c.mask1.shape == (60, 80)
    pts = np.array([[0.0, 0.0], [30.5, 17.0], [79.0, 59.0]])
    o = np.array([10.0, 20.0])
    np.testing.assert_allclose(apply_homography(c.H_gt, pts) + o, apply_homography(H, pts + o), atol=1e-9)


def test_warp_crop_by_construction():
    """Same-grid pairs: image1(H p) = B(p + o) with image0 = crop of A at offset o."""
    B = coord_image(120, 400)
    H = random_homography(pair_rng(0, "same"), (120, 300))
    o = (57, 0)
    img1, valid = warp_crop(B, o, H, (120, 300))
    assert valid.mean() > 0.7
    p = np.argwhere(np.ones((120, 300), bool))[::97, ::-1].astype(float)
    q = apply_homography(H, p)
    inside = (q[:, 0] >= 1) & (q[:, 0] <= 298) & (q[:, 1] >= 1) & (q[:, 1] <= 118)
    qi = np.rint(q[inside]).astype(int)
    ok = valid[qi[:, 1], qi[:, 0]]
    # sample image1 exactly at q = H p (bilinear) and compare with B(p + o) = p + o
    import cv2

    mx = q[inside][ok, 0].astype(np.float32)[None]
    my = q[inside][ok, 1].astype(np.float32)[None]
    got = cv2.remap(img1, mx, my, cv2.INTER_LINEAR)[0]
    np.testing.assert_allclose(got, p[inside][ok] + o, atol=0.05)


def test_random_homography_is_small():
    H = random_homography(pair_rng(0, "x"), (128, 256))
    c = np.array([[0, 0], [255, 0], [255, 127], [0, 127.0]])
    d = np.linalg.norm(apply_homography(H, c) - c, axis=1)
    assert d.max() < 15 + 2 * 2**0.5 + 256 * (0.05 + math.sin(math.radians(5))) and abs(H[2, :2]).max() < 1e-3


def test_border_mask():
    img = np.full((60, 60), 120, np.uint8)
    img[:10, :] = 0  # fill border
    img[30:34, 30:34] = 0  # dark feature inside: stays valid
    m = border_mask(img, threshold=10, grow=2)
    assert not m[:12].any()  # the fill plus the 2-px growth
    assert m[12:].all()  # including the dark feature that does not touch the frame


# ------------------------------------------------------------------------------- on real data
def test_srif_sets_on_shared_data(shared_data):
    prod = make_pair_set("srif-product", root=shared_data, limit=2, categories=["Optical-Depth", "Optical-Map"])
    assert [(s.category, s.id) for s in prod] == [("Optical-Depth", "141"), ("Optical-Depth", "142"),
                                                  ("Optical-Map", "141"), ("Optical-Map", "142")]
    p = prod[0].load()
    assert p.image0.shape == p.image1.shape == p.mask0.shape == p.mask1.shape
    assert p.mask1.mean() > 0.5 and p.modalities == ("optical", "depth")
    S = p.H_gt
    ang = math.degrees(math.atan2(S[1, 0], S[0, 0]))
    assert abs(ang) <= 5.0 and 0.95 <= math.sqrt(abs(np.linalg.det(S[:2, :2]))) <= 1.05
    np.testing.assert_array_equal(p.image1, prod[0].load().image1)  # deterministic
    pub = make_pair_set("srif-published", root=shared_data, limit=1, categories=["Optical-SAR"])
    q = pub[0].load()
    want = np.loadtxt(shared_data / "srif" / "Optical-SAR" / "gt_141.txt").reshape(2, 3)
    np.testing.assert_allclose(q.H_gt[:2], want)
    assert q.mask1.mean() < 0.95  # rotated SAR image: black corners masked out


def test_srif_product_training_split_for_audits(shared_data):
    """``split="train"``: the training pairs 1-140 re-warped the same way (the truth audits read them)."""
    train = srif_product_pairs(shared_data, categories=["Optical-Optical"], split="train")
    assert len(train) == 140 and {int(s.id) for s in train} == set(range(1, 141))
    assert [s.id for s in srif_product_pairs(shared_data, categories=["Optical-Optical"], limit=1)] == ["141"]
    p = train[0].load()
    assert p.set_name == "srif-product" and p.image0.shape == p.image1.shape
    with pytest.raises(ValueError, match="unknown split"):
        srif_product_pairs(shared_data, categories=["Optical-Optical"], split="test")


def test_srif_product_residual_is_small_on_real_pair(shared_data):
    """Undo H_gt on a product-regime Optical-Depth pair: the classical correlation finds no motion left."""
    from ufm_coreg.matching.classical import ClassicalMatcher

    p = make_pair_set("srif-product", root=shared_data, limit=1, categories=["Optical-Depth"])[0].load()
    back, v = warp_with_homography(p.image1, p.H_gt, p.image0.shape, src_valid=p.mask1)
    r = ClassicalMatcher(max_shift=16).match(p.image0, back, p.modalities, p.mask0, v)
    assert len(r) >= 5
    assert np.abs(np.median(r.keypoints0 - r.keypoints1, axis=0)).max() < 1.0


def test_same_grid_set_on_shared_data(shared_data):
    specs = make_pair_set("same-grid", root=shared_data)
    cats = {s.category for s in specs}
    assert {"SAR-Optical (S1 VV / S2 red)", "Red-NIR (L8 B4/B5)", "Red-Thermal (L8 B4/B10)"} <= cats
    ids = {s.id for s in specs}
    assert "bigearthnet/S1A_IW_GRDH_1SDV_20180204T043253_35VPK_57_38#0" in ids
    assert sum(i.startswith("sen1floods11/") for i in ids) == 2
    sp = next(s for s in specs if s.id == "landsat8/B4-B7#1")
    p = sp.load()
    assert p.image0.shape == p.image1.shape == (121, 300) and p.meta["rows"] == [482, 603]
    assert p.modalities == ("optical", "swir")
    # red and SWIR2 correlate strongly once image1 is brought back with H_gt, much less 4 px off
    back, v = warp_with_homography(p.image1, p.H_gt, p.image0.shape, src_valid=p.mask1)
    m = v & p.mask0

    def ncc(a, b):
        a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    assert ncc(p.image0, back) > 0.85
    assert ncc(np.roll(p.image0, 4, axis=1), back) < ncc(p.image0, back) - 0.2
    sen = next(s for s in specs if s.id.startswith("sen1floods11/")).load()
    assert sen.image0.shape == (128, 256) and sen.meta["rows"] == [384, 512]


def test_unknown_set():
    from ufm_coreg.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown evaluation set"):
        make_pair_set("hpatches")


def test_categories_filter_same_grid_and_cli(shared_data, tmp_path):
    cat = "SAR-Optical (S1 VV / S2 red)"
    specs = make_pair_set("same-grid", root=shared_data, limit=1, categories=[cat])
    assert specs and {s.category for s in specs} == {cat}
    from click.testing import CliRunner

    from ufm_coreg.cli.evaluate import evaluate

    r = CliRunner().invoke(evaluate, ["--set", "srif-product", "--categories", "No-Such", "--matchers", "classical",
                                      "--data", str(shared_data), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "in categories ['No-Such']" in r.output and "--categories" in r.output


def test_rotation_step_sets_the_searched_angles(shared_data, tmp_path):
    import json

    from click.testing import CliRunner

    from ufm_coreg.cli.evaluate import evaluate

    r = CliRunner().invoke(evaluate, ["--set", "srif-published", "--categories", "Optical-Depth", "--limit", "1",
                                      "--matchers", "classical", "--rotation-search", "--rotation-step", "120",
                                      "--no-plots", "--data", str(shared_data), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["config"]["rotation_angles"] == [0.0, 120.0, 240.0]
    assert "--rotation-search --rotation-step 120" in res["config"]["command"]
    assert "image1 at 0/120/240°" in (tmp_path / "o" / "results.md").read_text()


def test_published_similarity_range():
    from ufm_coreg.eval.pairs import published_similarity

    angles, scales, shifts = [], [], []
    for i in range(400):
        S = published_similarity(pair_rng(3, "t", i), (50.0, 40.0))
        angles.append(math.degrees(math.atan2(S[1, 0], S[0, 0])))
        scales.append(math.hypot(S[0, 0], S[1, 0]))
        shifts.append(np.linalg.norm(apply_homography(S, np.array([[50.0, 40.0]]))[0] - [50.0, 40.0]))
    a = np.abs(angles)
    assert a.min() >= 1.0 and a.max() <= 90.0 and a.max() > 80 and a.min() < 10
    assert 0.3 < np.mean(np.array(angles) > 0) < 0.7  # both senses
    assert 0.95 <= min(scales) and max(scales) <= 1.05
    assert max(shifts) <= 30.0 + 1e-9


def test_same_grid_published_set_on_shared_data(shared_data):
    prod = {s.id: s for s in make_pair_set("same-grid", root=shared_data)}
    specs = make_pair_set("same-grid-published", root=shared_data, seed=0)
    assert {s.id for s in specs} == set(prod) and {s.set_name for s in specs} == {"same-grid-published"}
    assert not any(s.set_name == "same-grid-published" for s in make_pair_set("all", root=shared_data, limit=1))
    sp = next(s for s in specs if s.id == "landsat8/B4-B7#1")
    p = sp.load()
    ang = math.degrees(math.atan2(p.H_gt[1, 0], p.H_gt[0, 0]))
    assert 1.0 <= abs(ang) <= 90.0
    # image1 holds the whole warped crop: every corner of image0 maps inside it
    h, w = p.image0.shape
    c = apply_homography(p.H_gt, np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float))
    assert (c >= -1e-6).all() and (c[:, 0] <= p.image1.shape[1] - 1 + 1e-6).all()
    assert (c[:, 1] <= p.image1.shape[0] - 1 + 1e-6).all()
    assert p.image0 is not None and p.image1.shape != p.image0.shape
    assert 0.05 < (~p.mask1).mean() < 0.9  # the rotation's invalid borders
    back, v = warp_with_homography(p.image1, p.H_gt, p.image0.shape, src_valid=p.mask1)
    m = v & p.mask0
    assert m.mean() > 0.9

    def ncc(a, b):
        a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    assert ncc(p.image0, back) > 0.85
    assert ncc(np.roll(p.image0, 4, axis=1), back) < ncc(p.image0, back) - 0.2
    # the seed moves the warp; the same seed repeats it
    again = make_pair_set("same-grid-published", root=shared_data, seed=0)
    other = make_pair_set("same-grid-published", root=shared_data, seed=1)
    pick = lambda ss: next(s for s in ss if s.id == sp.id).load().H_gt  # noqa: E731
    assert np.array_equal(pick(again), p.H_gt) and not np.allclose(pick(other), p.H_gt)


def test_scene_disjoint_set(shared_data):
    """Categories, modalities and shapes of the scene-disjoint set; its truth brings image1 back
    onto image0 (phase correlation of gradient magnitudes), and its SRIF pairs are srif-product's."""
    import cv2

    for folder in ("more/volkov_s1s2_manual", "more/tno_ir_vis", "s1s2/sen1floods11", "s1s2/bigearthnet"):
        if not (shared_data / folder).is_dir():
            pytest.skip(f"{folder} is absent from the shared data folder; the scene-disjoint set reads it")
    specs = make_pair_set("scene-disjoint", root=shared_data)
    count = {}
    for s in specs:
        count[s.category] = count.get(s.category, 0) + 1
    assert count == {"S1-S2 (Volkov Texas)": 29, "S1-S2 (Sen1Floods11)": 1, "S1-S2 (BigEarthNet)": 2,
                     "Optical-Infrared": 20, "Optical-Depth": 20, "Optical-Map": 20, "Optical-Optical": 20,
                     "Nighttime": 20, "Thermal-Visible (TNO)": 8}
    assert {s.set_name for s in specs} == {"scene-disjoint"}
    assert not any(s.set_name == "scene-disjoint" for s in make_pair_set("all", root=shared_data, limit=1))

    def residual(p):
        from _alignment import bounded_shift

        h, w = p.image0.shape[:2]
        back = cv2.warpPerspective(np.asarray(p.image1, np.float32), p.H_gt, (w, h),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return bounded_shift(np.asarray(p.image0, np.float32), back)

    by_cat = {}
    for s in specs:
        by_cat.setdefault(s.category, []).append(s)
    tx = [s.load() for s in by_cat["S1-S2 (Volkov Texas)"][:6]]
    for p in tx:
        assert p.modalities == ("optical", "sar") and p.image0.dtype == np.uint8
        assert p.image0.shape == p.image1.shape and max(p.image0.shape) <= 512
        S = p.H_gt
        assert abs(np.linalg.det(S[:2, :2]) - 1) < 0.11 and np.abs(S[:2, 2]).max() < 60
    assert np.median([residual(p) for p in tx]) < 3.0
    fl = by_cat["S1-S2 (Sen1Floods11)"][0].load()
    assert fl.image0.dtype == np.float32 and residual(fl) < 2.0
    be = [s.load() for s in by_cat["S1-S2 (BigEarthNet)"]]
    assert all(max(p.image0.shape) <= 120 and "35VPK" in p.id for p in be)
    tno = [s.load() for s in by_cat["Thermal-Visible (TNO)"]]
    assert all(p.modalities == ("optical", "thermal") for p in tno)
    # TNO's registration is approximate (a few px, not confirmed at pixel level): most pairs' best shift
    # in a ± 24 px search is within 8 px of the truth
    from _alignment import bounded_shift

    near = [bounded_shift(p.image0.astype(np.float32), cv2.warpPerspective(
        p.image1.astype(np.float32), p.H_gt, p.image0.shape[::-1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP),
        radius=24) <= 8 for p in tno]
    assert sum(near) >= 6, near
    a = by_cat["Optical-Depth"][0].load()
    b = make_pair_set("srif-product", root=shared_data, limit=1, categories=["Optical-Depth"])[0].load()
    np.testing.assert_array_equal(a.H_gt, b.H_gt)
    np.testing.assert_array_equal(a.image1, b.image1)
    only = make_pair_set("scene-disjoint", root=shared_data, categories=["Thermal-Visible (TNO)"], limit=3)
    assert [s.category for s in only] == ["Thermal-Visible (TNO)"] * 3
