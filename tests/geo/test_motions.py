"""Two motions in a GCP set (geo.filtering.split_motions): clouds against the ground, parallax."""
from __future__ import annotations

import numpy as np
import pytest

from ufm_coreg.errors import ConfigError
from ufm_coreg.geo.filtering import MotionConfig, exclude_second_motion, split_motions
from ufm_coreg.geo.gcps import GCPSet


def _positions(n, rng, size=600.0):
    return rng.uniform(0, size, (n, 2))


def _ground(xy, size=600.0):
    """A gradual misregistration: shift, a small rotation and a quadratic term of ~2 px."""
    u = xy / size - 0.5
    dx = 3.4 + 0.8 * u[:, 0] - 0.5 * u[:, 1] + 2.0 * u[:, 0] ** 2
    dy = -2.2 + 0.4 * u[:, 0] + 0.6 * u[:, 1] - 1.5 * u[:, 0] * u[:, 1]
    return np.column_stack([dx, dy])


def test_clouds_moving_against_the_ground_are_found_and_excluded():
    rng = np.random.default_rng(3)
    xy = _positions(400, rng)
    d = _ground(xy) + rng.normal(0, 0.08, (400, 2))
    cloud = (xy[:, 1] > 150) & (xy[:, 1] < 330) & (xy[:, 0] > 100) & (xy[:, 0] < 420)  # a cloud field
    cloud &= rng.uniform(size=400) < 0.7  # ground seen between the clouds
    d[cloud] += (-0.45, 0.9)
    keep, entry = split_motions(xy, d, np.ones(400))
    assert entry["found"] is True, entry
    assert entry["name"] == "second motion" and entry["in"] == 400
    assert np.array_equal(~keep, cloud)  # every cloud GCP and nothing else
    assert entry["n_excluded"] == int(cloud.sum()) and entry["out"] == 400 - int(cloud.sum())
    np.testing.assert_allclose(entry["offset_px"], (-0.45, 0.9), atol=0.08)
    assert 0.1 < entry["area_fraction"] < 0.3  # the cloud field's hull against the whole set's
    assert entry["share"] == pytest.approx(cloud.mean(), abs=1e-3)
    x0, y0, x1, y1 = entry["bbox"]
    assert 100 <= x0 and x1 <= 420 and 150 <= y0 and y1 <= 330


def test_the_spread_group_is_the_ground_even_when_the_clouds_hold_more_gcps():
    """A dense cloud deck (more GCPs, over a third of the scene) against fewer ground GCPs all over it."""
    rng = np.random.default_rng(5)
    ground_xy = _positions(150, rng)
    cloud_xy = rng.uniform(50, 350, (180, 2))
    xy = np.vstack([ground_xy, cloud_xy])
    d = _ground(xy) + rng.normal(0, 0.05, (330, 2))
    d[150:] += (1.0, 0.3)
    keep, entry = split_motions(xy, d, np.ones(330))
    assert entry["found"] is True, entry
    assert entry["share"] > 0.5  # the excluded group holds most of the weight
    assert keep[:150].all() and not keep[150:].any()
    np.testing.assert_allclose(entry["offset_px"], (1.0, 0.3), atol=0.08)


def test_one_motion_with_noise_and_outliers_is_not_split():
    rng = np.random.default_rng(7)
    xy = _positions(300, rng)
    d = _ground(xy) + rng.normal(0, 0.15, (300, 2))
    d[:6] += rng.normal(0, 5, (6, 2))  # a few gross outliers: no group
    keep, entry = split_motions(xy, d, rng.uniform(0.5, 2.0, 300))
    assert entry["found"] is False and keep.all(), entry


@pytest.mark.parametrize("amp", [2.0, 6.0])
def test_a_gradual_polynomial_field_is_not_split(amp):
    """A smooth cubic distortion of several pixels is one motion, however large."""
    rng = np.random.default_rng(11)
    xy = _positions(400, rng)
    u = xy / 600.0 - 0.5
    d = _ground(xy) + amp * np.column_stack([u[:, 0] ** 3 - 0.5 * u[:, 1] ** 2 * u[:, 0],
                                            u[:, 1] ** 3 + 0.7 * u[:, 0] ** 2])
    d += rng.normal(0, 0.08, (400, 2))
    keep, entry = split_motions(xy, d, np.ones(400))
    assert entry["found"] is False and keep.all(), entry


def test_a_small_offset_or_a_small_group_is_not_a_second_motion():
    rng = np.random.default_rng(13)
    xy = _positions(300, rng)
    d = _ground(xy) + rng.normal(0, 0.08, (300, 2))
    small = xy[:, 0] < 150
    d2 = d.copy()
    d2[small] += (0.15, 0.0)  # below min_offset_px
    assert split_motions(xy, d2, np.ones(300))[1]["found"] is False
    tiny = (xy[:, 0] < 60) & (xy[:, 1] < 300)  # ~5 % of the GCPs
    d3 = d.copy()
    d3[tiny] += (1.0, 1.0)
    assert tiny.mean() < MotionConfig().min_share
    assert split_motions(xy, d3, np.ones(300))[1]["found"] is False


def test_on_a_gcp_set_and_the_config_checks():
    rng = np.random.default_rng(17)
    xy = _positions(200, rng)
    d = _ground(xy) + rng.normal(0, 0.05, (200, 2))
    cloud = (xy[:, 0] > 300) & (xy[:, 1] > 300) & (rng.uniform(size=200) < 0.8)
    d[cloud] += (0.0, -0.8)
    g = GCPSet(ref_xy=xy, mov_xy=xy + d, confidence=np.ones(200), sigma2=np.full(200, 0.04),
               tile_id=np.zeros(200, int))
    kept, entry = exclude_second_motion(g)
    assert entry["found"] and len(kept) == 200 - int(cloud.sum())
    assert kept.ref_xy[:, 0].min() <= 300 or kept.ref_xy[:, 1].min() <= 300
    few = g.subset(np.arange(15))
    same, entry = exclude_second_motion(few)
    assert same is few and entry["found"] is False and "too few" in entry["note"]
    with pytest.raises(ConfigError, match="min_share"):
        MotionConfig(min_share=-1)
    with pytest.raises(ConfigError, match="min_points"):
        MotionConfig(min_points=0)
