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


# --------------------------------------------------------------------------------------------------
# band-to-band parallax (geo.parallax): heights along one direction, of either sign
# --------------------------------------------------------------------------------------------------

from ufm_coreg.geo.parallax import ParallaxConfig, exclude_parallax, parallax_heights  # noqa: E402

_ALONG = np.array([-0.38, 0.92]) / np.hypot(-0.38, 0.92)


def _curved(xy, size=600.0):
    """A poly2 misregistration of up to ~4 px at the corners."""
    u = xy / (size / 2) - 1.0
    dx = 1.0 + 1.5 * u[:, 0] ** 2 + 0.8 * u[:, 0] * u[:, 1] - 0.6 * u[:, 1]
    dy = -0.5 + 1.2 * u[:, 1] ** 2 - 1.0 * u[:, 0] ** 2 + 0.7 * u[:, 0]
    return np.column_stack([dx, dy])


def _cloudy(seed, field, n=300, noise=0.06):
    """GCPs on a ground ``field``; ~60 % of those above row 380 on clouds of heights 0.3-1.6 px
    along one direction, the sign flipping at column 420 (two staggered detector modules)."""
    rng = np.random.default_rng(seed)
    xy = _positions(n, rng)
    ground = field(xy)
    d = ground + rng.normal(0, noise, (n, 2))
    cloud = (xy[:, 1] < 380) & (rng.uniform(size=n) < 0.6)
    h = rng.uniform(0.3, 1.6, n) * np.where(xy[:, 0] > 420, -1.0, 1.0)
    d[cloud] += h[cloud, None] * _ALONG
    return xy, d, cloud, ground, h


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("field", [_ground, _curved], ids=["gradual", "poly2"])
def test_parallax_heights_are_found_and_the_ground_recovered(seed, field):
    xy, d, cloud, ground, h = _cloudy(seed, field)
    keep, entry = parallax_heights(xy, d, np.ones(len(xy)))
    assert entry["found"] is True and entry["name"] == "parallax", entry
    assert entry["ground_extent"] > 0.9
    assert np.degrees(np.arccos(min(abs(float(np.dot(entry["direction"], _ALONG))), 1.0))) < 2.0
    assert entry["direction"][1] > 0  # pointing down the rows
    assert np.mean(keep == ~cloud) > 0.97  # the cloud GCPs and (nearly) nothing else
    assert entry["n_excluded"] == int((~keep).sum()) and entry["n_out"] == int(keep.sum())
    assert entry["n_positive"] > 10 and entry["n_negative"] > 10  # both detector modules
    hp = entry["height_px"]
    assert -1.7 < hp["min"] < -1.2 and 1.2 < hp["max"] < 1.7
    # the ground recovered: a quadratic on the kept GCPs against the true field
    from ufm_coreg.geo.transforms import fit_transform

    T = fit_transform("poly2", xy[keep], xy[keep] + d[keep], np.ones(int(keep.sum())))
    err = T(xy) - xy - ground
    assert np.sqrt((err ** 2).sum(1).mean()) < 0.05
    # all GCPs in one quadratic field: pulled towards the clouds by several times that
    T_all = fit_transform("poly2", xy, xy + d, np.ones(len(xy)))
    assert np.sqrt(((T_all(xy) - xy - ground) ** 2).sum(1).mean()) > 0.15


def test_a_single_cloud_deck_is_parallax_of_one_height():
    """The constant offset of the second-motion test lies along one direction too."""
    rng = np.random.default_rng(3)
    xy = _positions(400, rng)
    d = _ground(xy) + rng.normal(0, 0.08, (400, 2))
    cloud = (xy[:, 1] > 150) & (xy[:, 1] < 330) & (xy[:, 0] > 100) & (xy[:, 0] < 420)
    cloud &= rng.uniform(size=400) < 0.7
    d[cloud] += (-0.45, 0.9)
    keep, entry = parallax_heights(xy, d, np.ones(400))
    assert entry["found"] and np.array_equal(~keep, cloud), entry
    assert entry["height_px"]["max"] - entry["height_px"]["min"] < 0.4  # one height


def test_a_dense_cloud_deck_is_not_taken_for_the_ground():
    """A deck holding more GCPs than the ground, over a quarter of the scene: the largest consensus
    along the line is the deck, whose extent says it is not the ground; nothing is excluded (the
    second-motion check, which weighs the extent, finds it)."""
    rng = np.random.default_rng(5)
    xy = np.vstack([_positions(150, rng), rng.uniform(50, 350, (180, 2))])
    d = _ground(xy) + rng.normal(0, 0.05, (330, 2))
    d[150:] += (0.4, 1.0)
    keep, entry = parallax_heights(xy, d, np.ones(330))
    assert entry["found"] is False and keep.all(), entry
    assert entry["ground_extent"] < ParallaxConfig().min_ground_extent
    assert split_motions(xy, d, np.ones(330))[1]["found"] is True


def test_a_ground_that_bends_only_along_the_direction_is_not_trusted():
    """Clouds over a ground whose field tilts by 4 px along the parallax direction and not across it:
    the heights cannot be told from the field (on a real scene such a ground passes through a cloud
    deck), so nothing is excluded."""
    xy, d, cloud, ground, h = _cloudy(0, _ground)
    u = xy[:, 0] / 600.0
    d = d + (4.0 * u)[:, None] * _ALONG
    keep, entry = parallax_heights(xy, d, np.ones(len(xy)))
    assert entry["found"] is False and keep.all(), entry
    assert entry["along_tilt_px"] - entry["cross_tilt_px"] > ParallaxConfig().max_along_excess_px
    # the same ground bending both ways (a rotation) is a misregistration: parallax found
    rot = _cloudy(0, _ground)[1] + 3.0 * np.column_stack([-(xy[:, 1] / 600.0), u])
    assert parallax_heights(xy, rot, np.ones(len(xy)))[1]["found"] is True


@pytest.mark.parametrize("amp", [2.0, 6.0])
def test_a_gradual_cubic_field_is_not_parallax(amp):
    rng = np.random.default_rng(11)
    xy = _positions(400, rng)
    u = xy / 600.0 - 0.5
    d = _ground(xy) + amp * np.column_stack([u[:, 0] ** 3 - 0.5 * u[:, 1] ** 2 * u[:, 0],
                                            u[:, 1] ** 3 + 0.7 * u[:, 0] ** 2])
    d += rng.normal(0, 0.08, (400, 2))
    keep, entry = parallax_heights(xy, d, np.ones(400))
    assert entry["found"] is False and keep.all(), entry


@pytest.mark.parametrize("noise", [0.05, 0.3])
def test_noise_and_outliers_are_not_parallax(noise):
    rng = np.random.default_rng(7)
    xy = _positions(300, rng)
    d = _curved(xy) + rng.normal(0, noise, (300, 2))
    d[:6] += rng.normal(0, 5, (6, 2))
    keep, entry = parallax_heights(xy, d, rng.uniform(0.5, 2.0, 300))
    assert entry["found"] is False and keep.all(), entry


def test_clouds_moving_every_which_way_are_not_parallax():
    """Heights need one direction: the same clouds displaced in random directions are not on a line."""
    xy, d, cloud, ground, h = _cloudy(4, _ground)
    rng = np.random.default_rng(9)
    ang = rng.uniform(0, 2 * np.pi, len(xy))
    d2 = d.copy()
    d2[cloud] = ground[cloud] + np.abs(h[cloud, None]) * np.column_stack([np.cos(ang), np.sin(ang)])[cloud]
    assert parallax_heights(xy, d, np.ones(len(xy)))[1]["found"] is True
    keep, entry = parallax_heights(xy, d2, np.ones(len(xy)))
    assert entry["found"] is False and keep.all(), entry
    assert entry["cross_ratio"] > ParallaxConfig().max_cross_ratio


def test_exclude_parallax_on_a_gcp_set_and_the_config_checks():
    xy, d, cloud, ground, h = _cloudy(5, _ground, n=200)
    g = GCPSet(ref_xy=xy, mov_xy=xy + d, confidence=np.ones(200), sigma2=np.full(200, 0.04),
               tile_id=np.zeros(200, int))
    kept, entry = exclude_parallax(g)
    assert entry["found"] and len(kept) == entry["n_out"] == 200 - entry["n_excluded"]
    assert abs(entry["n_excluded"] - int(cloud.sum())) <= 3
    few = g.subset(np.arange(15))
    same, entry = exclude_parallax(few)
    assert same is few and entry["found"] is False and "too few" in entry["note"]
    empty, entry = exclude_parallax(g.subset(np.zeros(200, bool)))
    assert len(empty) == 0 and entry["found"] is False
    with pytest.raises(ConfigError, match="height_sigmas"):
        ParallaxConfig(height_sigmas=-1)
    with pytest.raises(ConfigError, match="samples"):
        ParallaxConfig(samples=0)


def test_the_engine_excludes_parallax_and_reports_it():
    """Stage 9 (engine.gcps.filter_gcps) on cloudy GCPs: a ``parallax`` stage after de-duplication,
    the kept GCPs the ground, one info line naming the direction and the heights."""
    from ufm_coreg.engine import gcps as stage
    from ufm_coreg.engine.state import RunState, Timer, make_config
    from ufm_coreg.geo.grid import GridSpec
    from ufm_coreg.progress import NullReporter

    class Infos(NullReporter):
        def __init__(self):
            self.lines = []

        def info(self, message):
            self.lines.append(message)

    xy, d, cloud, ground, h = _cloudy(6, _ground, n=300)
    s = RunState(make_config(None, {"matcher": "classical"}), Infos(), Timer(), "m.tif", "r.tif")
    s.grid = GridSpec("", (1.0, 0.0, 0.0, 0.0, -1.0, 600.0), 600, 600)
    s.fit_cfg = s.cfg.fit
    s.raw = GCPSet(ref_xy=xy, mov_xy=xy + d, confidence=np.ones(300), sigma2=np.full(300, 0.04),
                   tile_id=(xy[:, 0] // 200 + 3 * (xy[:, 1] // 200)).astype(int))
    stage.filter_gcps(s)
    names = [st["name"] for st in s.stages]
    assert "parallax" in names and names.index("parallax") > names.index("de-duplication"), names
    par = s.stages[names.index("parallax")]
    assert par["found"] and par["n_out"] == len(s.uncapped) == par["n_in"] - par["n_excluded"]
    index = {tuple(p): i for i, p in enumerate(xy)}
    entering = cloud[[index[tuple(p)] for p in s.uncapped.ref_xy]]
    assert entering.mean() < 0.03  # the fit's GCPs are the ground ...
    assert par["n_excluded"] >= 20  # ... once the cloud GCPs the staged filters left are out
    line = [m for m in s.reporter.lines if m.startswith("parallax was found and excluded")]
    dx, dy = par["direction"]
    assert len(line) == 1 and f"{par['n_excluded']} GCPs" in line[0] and f"({dx:+.2f}, {dy:+.2f})" in line[0]
    assert np.degrees(np.arccos(min(abs(float(np.dot(par["direction"], _ALONG))), 1.0))) < 3.0
