"""ufm_coreg.matching.content: local phase correlation says whether the images agree under a
homography (the UFM matcher's recheck on one-modality pairs)."""
from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from ufm_coreg.matching.content import MIN_WINDOWS, confirmed, local_shifts, warp_residual  # noqa: E402


def _pair(size=600):
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((size, size)) * 255).astype(np.float32), (0, 0), 2)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    H = np.array([[0.98, 0.02, 9.0], [-0.03, 1.01, 5.0], [0, 0, 1.0]])  # image0 -> image1 pixels
    im1 = cv2.warpPerspective(img, H, (size, size))
    valid1 = cv2.warpPerspective(np.ones_like(img), H, (size, size)) > 0.5
    return img, im1, valid1, H


def test_the_right_homography_is_confirmed_a_wrong_one_measured():
    img, im1, valid1, H = _pair()
    row = warp_residual(img, im1, H, None, valid1)
    assert row["windows"] >= MIN_WINDOWS and row["residual_px"] < 0.2 and confirmed(row), row
    off = H @ np.array([[1, 0, 4.0], [0, 1, -3.0], [0, 0, 1.0]])  # 5 px wrong in image0's frame
    row = warp_residual(img, im1, off, None, valid1)
    assert abs(row["residual_px"] - 5.0) < 0.3 and not confirmed(row), row
    assert confirmed(row, agree=6.0)


def test_nothing_to_measure_confirms_nothing():
    img, im1, valid1, H = _pair()
    assert warp_residual(img, im1, None) == {"windows": 0, "residual_px": None}
    assert warp_residual(img, im1, H, np.zeros(img.shape, bool), valid1)["windows"] == 0  # all invalid
    flat = np.full((300, 300), 100.0, np.float32)
    assert len(local_shifts(flat, flat, np.ones(flat.shape, bool))) == 0  # no texture
    small = warp_residual(img[:250, :250], img[:250, :250], np.eye(3))  # 4 windows: too few to confirm
    assert small["windows"] == 4 and small["residual_px"] < 0.1 and not confirmed(small)
    assert not confirmed({"windows": 20, "residual_px": None})
