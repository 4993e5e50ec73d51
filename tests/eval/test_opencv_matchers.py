"""The OpenCV baselines on a synthetic pair with a known warp, masks, dtypes, and one real SRIF pair."""
from __future__ import annotations

import numpy as np
import pytest

from ufm_coreg.eval.metrics import corner_error, mma
from ufm_coreg.geo.homography import estimate_homography
from ufm_coreg.eval.pairs import make_pair_set, warp_with_homography
from ufm_coreg.matching.base import BaseMatcher
from ufm_coreg.matching.opencv import AkazeMatcher, OrbMatcher, SiftMatcher, to_uint8

MATCHERS = [SiftMatcher, OrbMatcher, AkazeMatcher]


def texture(h=240, w=280, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s, a in ((2, 1.0), (5, 1.5), (12, 2.0)):
        n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), s)
        img += a * n / n.std()
    return img


@pytest.fixture(scope="module")
def synthetic_pair():
    img0 = texture()
    t = np.radians(4.0)
    H = np.array([[1.03 * np.cos(t), -1.03 * np.sin(t), 9.0], [1.03 * np.sin(t), 1.03 * np.cos(t), -6.0], [0, 0, 1]])
    img1, valid1 = warp_with_homography(img0, np.linalg.inv(H), img0.shape)  # img1(H p) = img0(p)
    return img0, img1, valid1, H


@pytest.mark.parametrize("cls", MATCHERS)
def test_recovers_known_warp(cls, synthetic_pair):
    img0, img1, valid1, H = synthetic_pair
    m = cls()
    assert isinstance(m, BaseMatcher) and m.name in {"sift", "orb", "akaze"}
    r = m.match(img0, img1, ("optical", "optical"), None, valid1)
    assert len(r) >= 30
    assert r.confidence.min() >= 0 and r.confidence.max() <= 1
    assert np.all(np.diff(r.confidence) <= 0)  # best first
    H_est, inl = estimate_homography(r.keypoints0, r.keypoints1)
    assert corner_error(H_est, H, img0.shape) < 1.5
    assert mma(r.keypoints0, r.keypoints1, H, [3])[0] > 0.6


@pytest.mark.parametrize("cls", MATCHERS)
def test_masks_are_respected(cls, synthetic_pair):
    img0, img1, valid1, H = synthetic_pair
    mask0 = np.ones(img0.shape, bool)
    mask0[:, :140] = False
    img0n = img0.copy()
    img0n[:20] = np.nan  # NaN is invalid too
    r = cls().match(img0n, img1, ("optical", "optical"), mask0, valid1)
    assert len(r) > 5
    assert (r.keypoints0[:, 0] >= 139.5).all() and (r.keypoints0[:, 1] >= 19.5).all()
    k1 = np.rint(r.keypoints1).astype(int)
    assert valid1[k1[:, 1], k1[:, 0]].all()


def test_dtypes_batch_and_empty(synthetic_pair):
    img0, img1, valid1, H = synthetic_pair
    u16 = (np.clip((img0 - img0.min()) / np.ptp(img0), 0, 1) * 40000 + 1000).astype(np.uint16)
    rgb = np.dstack([u16, u16, u16])
    m = SiftMatcher()
    r = m.match(rgb, img1, ("optical", "optical"), None, valid1)
    H_est, _ = estimate_homography(r.keypoints0, r.keypoints1)
    assert corner_error(H_est, H, img0.shape) < 1.5
    out = m.match_batch([(img0, img1), (u16, img1)], masks=[(None, valid1), (None, valid1)])
    assert len(out) == 2 and all(len(x) >= 30 for x in out)
    flat = np.zeros((64, 64), np.float32)
    for cls in MATCHERS:
        e = cls().match(flat, flat)
        assert len(e) == 0 and e.keypoints0.shape == (0, 2)
    assert to_uint8(img0, "optical").dtype == np.uint8


def test_sift_on_srif_optical_optical_product_pair(shared_data):
    """Optical-Optical pair 159 in the product regime (seed 0): SIFT gets the warp within a few px."""
    spec = next(s for s in make_pair_set("srif-product", root=shared_data, categories=["Optical-Optical"])
                if s.id == "159")
    p = spec.load()
    r = SiftMatcher().match(p.image0, p.image1, p.modalities, p.mask0, p.mask1)
    H_est, inl = estimate_homography(r.keypoints0, r.keypoints1)
    assert inl.sum() >= 15
    assert corner_error(H_est, p.H_gt, p.image0.shape) < 5.0
