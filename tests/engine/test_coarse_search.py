"""The engine's coarse search (ufm_coreg.coarse): a displacement larger than any tile matcher searches,
found on a coarse grid of the whole overlap, applied by reading the moving tiles displaced by it."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from ufm_coreg import coarse
from ufm_coreg.api import coregister
from ufm_coreg.demo import check_point_errors, make_demo_pair
from ufm_coreg.errors import ConfigError, UfmError
from ufm_coreg.geo.grid import GridSpec
from ufm_coreg.geo.raster import open_raster, select_bands

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
CHIP = DATA / "s1s2" / "sen1floods11"


@pytest.fixture(scope="module")
def far_pair(tmp_path_factory):
    """A 512² demo pair whose content is 60 px right and 45 px up of the reference's: beyond the
    16 px the classical matcher searches by default."""
    return make_demo_pair(tmp_path_factory.mktemp("far"), size=512, shift=(60.0, -45.0), rotation_deg=0.1)


def _grid(path):
    return GridSpec.of_raster(open_raster(path, "reference"))


def test_coarse_offset_finds_a_large_shift_and_rounds_it(far_pair):
    mov, ref = open_raster(far_pair.moving, "moving"), open_raster(far_pair.reference, "reference")
    out = coarse.coarse_offset((mov.path, select_bands(mov, 1, False, "")), (ref.path, select_bands(ref, 1, False, "")),
                               GridSpec.of_raster(ref), ("optical", "optical"))
    json.dumps(out)  # goes to the report as it is
    assert out["applied"] and out["confident"], out["reason"]
    # S(q) = q + (60, -45) (moving px -> reference px), so T(p) = S⁻¹(p) ~ p + (-60, 45)
    assert np.allclose(out["estimate_px"], [-60.0, 45.0], atol=1.5), out
    assert out["offset"] == [int(round(out["estimate_px"][0])), int(round(out["estimate_px"][1]))]
    assert out["search_px"] == pytest.approx(coarse.SEARCH_FRACTION * 512)


def test_coarse_offset_leaves_a_small_shift_to_the_tiles(tmp_path):
    pair = make_demo_pair(tmp_path, size=512, shift=(5.0, -3.0))
    mov, ref = open_raster(pair.moving, "moving"), open_raster(pair.reference, "reference")
    out = coarse.coarse_offset((mov.path, select_bands(mov, 1, False, "")), (ref.path, select_bands(ref, 1, False, "")),
                               GridSpec.of_raster(ref), ("optical", "optical"))
    assert out["confident"] and not out["applied"]
    assert out["offset"] == [0, 0]
    assert np.allclose(out["estimate_px"], [-5.0, 3.0], atol=1.0)
    assert "left to the tile matchers" in out["reason"]


def test_coarse_offset_off_and_a_small_max_shift_skip_the_search(far_pair):
    mov, ref = open_raster(far_pair.moving, "moving"), open_raster(far_pair.reference, "reference")
    sides = ((mov.path, select_bands(mov, 1, False, "")), (ref.path, select_bands(ref, 1, False, "")))
    grid = GridSpec.of_raster(ref)
    off = coarse.coarse_offset(*sides, grid, ("optical", "optical"), mode="off")
    assert not off["applied"] and off["estimate_px"] is None and off["reason"] == "off"
    small = coarse.coarse_offset(*sides, grid, ("optical", "optical"), max_shift=8)
    assert not small["applied"] and small["estimate_px"] is None and "below" in small["reason"]


def test_the_engine_aligns_a_pair_beyond_the_tile_search(far_pair, tmp_path):
    """Without the coarse search the classical tiles find nothing consistent and the run is
    refused; with it (the default) the run is aligned to the check points."""
    with pytest.raises(UfmError):
        coregister(far_pair.moving, far_pair.reference, output=tmp_path / "off.tif", matcher="classical",
                   coarse_search="off")
    assert not (tmp_path / "off.tif").exists()
    res = coregister(far_pair.moving, far_pair.reference, output=tmp_path / "on.tif", matcher="classical")
    assert res.status == "aligned", res.verdict
    cs = res.report["coarse_search"]
    assert cs["applied"] and abs(cs["offset"][0] + 60) <= 1 and abs(cs["offset"][1] - 45) <= 1
    err = check_point_errors(far_pair, res.transform)
    assert err["rmse_px"] < 0.2, err
    saved = json.loads((tmp_path / "on.report.json").read_text())
    assert saved["coarse_search"]["offset"] == cs["offset"]


def test_the_moving_tile_is_read_displaced_with_its_mask(far_pair, tmp_path):
    """TileTask.moving_offset: the moving tile (and its mask window) is the work grid's window moved by
    the offset; the reference tile is unchanged."""
    from rasterio.windows import Window

    from ufm_coreg.execute.tasks import MatcherSpec, TileTask, read_tile_pair
    from ufm_coreg.geo.masks import MaskWindow
    from ufm_coreg.geo.tiling import Tile

    grid = _grid(far_pair.reference)
    mask = tmp_path / "mask.tif"
    valid = np.ones((grid.height, grid.width), np.uint8)
    valid[:, 300:] = 0  # masked right of column 300
    with rasterio.open(mask, "w", driver="GTiff", width=grid.width, height=grid.height, count=1, dtype="uint8",
                       crs=rasterio.crs.CRS.from_wkt(grid.crs_wkt), transform=grid.affine) as d:
        d.write(valid, 1)
    tile = Tile(0, 100, 120, 128, 96)
    base = TileTask(tile, (far_pair.moving, (1,)), (far_pair.reference, (1,)), grid, ("optical", "optical"),
                    MatcherSpec("none"))
    whole = TileTask(Tile(1, 0, 0, grid.width, grid.height), base.moving, base.reference, grid, base.modalities,
                     MatcherSpec("none"))
    m_all, _, r_all, _ = read_tile_pair(whole)
    dx, dy = 37, -21
    win = Window(tile.col + dx, tile.row + dy, tile.width, tile.height)
    task = TileTask(tile, base.moving, base.reference, grid, base.modalities, MatcherSpec("none"),
                    masks=(MaskWindow.from_file(mask, win), None), moving_offset=(dx, dy))
    m, mv, r, rv = read_tile_pair(task)
    assert np.array_equal(m, m_all[tile.row + dy: tile.row + dy + tile.height, tile.col + dx: tile.col + dx + tile.width])
    assert np.array_equal(r, r_all[tile.row: tile.row + tile.height, tile.col: tile.col + tile.width])
    # the mask moved with the moving tile: its columns >= 300 of the work grid are tile columns >= 300 - 137
    assert mv[:, : 300 - (tile.col + dx)].all() and not mv[:, 300 - (tile.col + dx):].any()
    assert rv.all()


def test_task_masks_displace_the_moving_window_only(tmp_path, far_pair):
    from ufm_coreg.engine.masks import task_masks
    from ufm_coreg.geo.tiling import Tile

    grid = _grid(far_pair.reference)
    paths = {}
    for role in ("moving", "reference"):
        p = tmp_path / f"{role}.tif"
        with rasterio.open(p, "w", driver="GTiff", width=grid.width, height=grid.height, count=1, dtype="uint8",
                           crs=rasterio.crs.CRS.from_wkt(grid.crs_wkt), transform=grid.affine) as d:
            d.write(np.ones((grid.height, grid.width), np.uint8), 1)
        paths[role] = str(p)

    class Masks:
        def any(self):
            return True

        def path(self, role):
            return paths[role]

    m, r = task_masks(Masks(), Tile(0, 64, 32, 128, 128), (10, -7))
    assert (m.col, m.row, m.width, m.height) == (74, 25, 128, 128)
    assert (r.col, r.row) == (64, 32)


def test_coarse_search_is_a_checked_option():
    from ufm_coreg.config import CoregConfig

    assert CoregConfig().matching.coarse_search == "auto"
    assert CoregConfig.from_dict({"coarse_search": "off"}).matching.coarse_search == "off"
    with pytest.raises(ConfigError, match="coarse_search"):
        CoregConfig.from_dict({"coarse_search": "always"})


@pytest.mark.skipif(not CHIP.is_dir(), reason="needs ../shared/data/s1s2/sen1floods11 (the shared data)")
def test_sar_to_optical_georeferenced_100_px_off_is_aligned(tmp_path):
    """The Sen1Floods11 S1 VV chip with its georeferencing moved by 100 px against its S2 red
    band: every tile matcher searches far less; the default run (UFM) recovers it to a pixel."""
    with rasterio.open(CHIP / "S1" / "Spain_7370579_S1Hand.tif") as s:
        vv, prof = s.read(1), s.profile.copy()
    with rasterio.open(CHIP / "S2" / "Spain_7370579_S2Hand.tif") as s:
        red, rprof = s.read(4), s.profile.copy()
    rprof.update(count=1)
    with rasterio.open(tmp_path / "reference.tif", "w", **rprof) as d:
        d.write(red, 1)
    # the moving's pixel q is claimed where its pixel q + (-80, 60) truly is, so the content at
    # reference pixel p sits at moving work-grid pixel T(p) = p + (-80, 60)
    prof.update(count=1, transform=prof["transform"] @ Affine.translation(-80, 60))
    with rasterio.open(tmp_path / "moving.tif", "w", **prof) as d:
        d.write(vv, 1)
    res = coregister(tmp_path / "moving.tif", tmp_path / "reference.tif", output=tmp_path / "out.tif",
                     moving_modality="sar", reference_modality="optical")
    assert res.status == "aligned", res.verdict
    assert res.report["coarse_search"]["applied"]
    p = np.array([[100.0, 100.0], [250.0, 200.0], [300.0, 350.0]])
    assert np.abs(res.transform(p) - p - np.array([-80.0, 60.0])).max() < 1.5


def test_a_coarse_pixel_is_masked_when_any_of_its_work_pixels_is(tmp_path, far_pair):
    from ufm_coreg.coarse import _coarse_mask
    from ufm_coreg.geo.tiling import coarse_grid

    grid = _grid(far_pair.reference)
    valid = np.ones((grid.height, grid.width), np.uint8)
    valid[37, 101] = 0  # one masked work pixel
    p = tmp_path / "mask.tif"
    with rasterio.open(p, "w", driver="GTiff", width=grid.width, height=grid.height, count=1, dtype="uint8",
                       crs=rasterio.crs.CRS.from_wkt(grid.crs_wkt), transform=grid.affine) as d:
        d.write(valid, 1)
    cgrid, f = coarse_grid(grid, 4.0)
    m = _coarse_mask(p, cgrid)
    assert m.shape == (128, 128) and f == 4.0
    assert not m[37 // 4, 101 // 4] and m.sum() == m.size - 1


def test_the_run_masks_reach_the_coarse_search(far_pair, tmp_path):
    """A moving mask that hides everything leaves the coarse search no template (and nothing to move)."""
    grid = _grid(far_pair.reference)
    p = tmp_path / "all-masked.tif"
    with rasterio.open(p, "w", driver="GTiff", width=grid.width, height=grid.height, count=1, dtype="uint8",
                       crs=rasterio.crs.CRS.from_wkt(grid.crs_wkt), transform=grid.affine) as d:
        d.write(np.zeros((grid.height, grid.width), np.uint8), 1)

    class Masks:
        def any(self):
            return True

        def path(self, role):
            return str(p) if role == "moving" else None

    mov, ref = open_raster(far_pair.moving, "moving"), open_raster(far_pair.reference, "reference")
    out = coarse.coarse_offset((mov.path, select_bands(mov, 1, False, "")), (ref.path, select_bands(ref, 1, False, "")),
                               grid, ("optical", "optical"), masks=Masks())
    assert not out["applied"] and out["n_matches"] == 0 and out["reason"].startswith("no match")


def test_a_refused_run_says_what_the_coarse_search_did():
    from ufm_coreg.geo.quality import Verdict, suggest

    v = Verdict("refused", ["only 0 good GCPs"])
    moved = suggest(v, {"coarse": {"applied": True, "offset": [40, -30], "confident": True, "search_px": 102.4}})
    assert any("moved the moving tiles by [40, -30] px" in s and "--coarse-search off" in s for s in moved)
    unsure = suggest(v, {"coarse": {"applied": False, "confident": False, "search_px": 102.4}})
    assert any("± 102.4 px" in s and "larger --max-shift" in s for s in unsure)
    small = suggest(v, {"coarse": {"applied": False, "confident": True, "search_px": 102.4}})
    assert not any("coarse search" in s for s in small)
    off = suggest(v, {"coarse": {"applied": False, "confident": False, "search_px": None}})
    assert not any("coarse search" in s for s in off)


def test_a_process_pool_reads_the_displaced_tiles_too(far_pair, tmp_path):
    """The offset travels inside the pickled tile task: two worker processes give the in-process result."""
    one = coregister(far_pair.moving, far_pair.reference, output=None, matcher="classical", tile_size=256)
    two = coregister(far_pair.moving, far_pair.reference, output=None, matcher="classical", tile_size=256, workers=2)
    assert one.report["coarse_search"]["applied"] and two.report["matcher"]["executor"] == "local-pool"
    assert one.report["coarse_search"]["offset"] == two.report["coarse_search"]["offset"]
    q = np.array([[100.0, 100.0], [400.0, 300.0]])
    np.testing.assert_allclose(two.transform(q), one.transform(q), atol=1e-9)
    assert check_point_errors(far_pair, two.transform)["rmse_px"] < 0.2
