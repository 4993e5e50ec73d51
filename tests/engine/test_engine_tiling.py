"""Tiles: laying, the coarse coverage estimate, skipping invalid tiles and the even cap."""
from __future__ import annotations

import numpy as np

from ufm_coreg.geo.tiling import Coverage, farthest_point_order, lay_tiles, select_tiles


def test_lay_tiles_covers_the_grid_with_flush_edges():
    tiles = lay_tiles(1000, 700, 256, 32)
    cols = sorted({t.col for t in tiles})
    rows = sorted({t.row for t in tiles})
    assert cols[0] == 0 and cols[-1] + 256 == 1000
    assert rows[0] == 0 and rows[-1] + 256 == 700
    assert all(b - a <= 224 for a, b in zip(cols, cols[1:]))  # step = size - overlap
    cover = np.zeros((700, 1000), bool)
    for t in tiles:
        assert t.width == t.height == 256
        cover[t.row:t.row + t.height, t.col:t.col + t.width] = True
    assert cover.all()
    assert [t.id for t in tiles] == list(range(len(tiles)))


def test_small_grid_gets_one_clipped_tile():
    tiles = lay_tiles(100, 60, 512)
    assert len(tiles) == 1 and (tiles[0].width, tiles[0].height) == (100, 60)


def test_select_skips_low_valid_tiles_and_caps_evenly():
    tiles = lay_tiles(1024, 1024, 128)  # 8 × 8 tiles
    valid = np.ones((1024, 1024), bool)
    valid[:, :256] = False  # the two left columns of tiles hold no data
    cov = Coverage(valid, 1.0, 0.75, 1.0)
    sel, status = select_tiles(tiles, cov, min_valid=0.5, max_tiles=64)
    assert len(sel) == 48
    skipped = [t for t in tiles if status[t.id][0].startswith("skipped")]
    assert {t.col for t in skipped} == {0, 128} and len(skipped) == 16
    sel, status = select_tiles(tiles, cov, min_valid=0.5, max_tiles=9)
    assert len(sel) == 9
    assert sum(s.startswith("not selected") for s, _ in status.values()) == 48 - 9
    # spread evenly: the selected tiles span the valid area (corners included)
    cols = [t.col for t in sel]
    rows = [t.row for t in sel]
    assert min(cols) == 256 and max(cols) == 896 and min(rows) == 0 and max(rows) == 896
    centres = np.array([t.centre for t in sel])
    d = np.hypot(*(centres[:, None] - centres[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min(axis=1).min() >= 256  # no two selected tiles are neighbours


def test_farthest_point_order_is_deterministic():
    pts = np.random.default_rng(0).uniform(0, 100, (50, 2))
    a = farthest_point_order(pts, 10)
    b = farthest_point_order(pts, 10)
    assert np.array_equal(a, b) and len(set(a.tolist())) == 10


def test_coverage_fraction_on_a_coarse_grid():
    valid = np.zeros((10, 10), bool)
    valid[:, :5] = True
    cov = Coverage(valid, 10.0, 0.5, 1.0)  # each coverage pixel = 10 work pixels
    from ufm_coreg.geo.tiling import Tile

    assert cov.fraction(Tile(0, 0, 0, 50, 100)) == 1.0
    assert cov.fraction(Tile(1, 50, 0, 50, 100)) == 0.0
    assert cov.fraction(Tile(2, 0, 0, 100, 100)) == 0.5
