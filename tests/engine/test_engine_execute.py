"""Executors and tile tasks: picklable tasks, in-order results, worker-side reads; the GCP cap."""
from __future__ import annotations

import pickle

import numpy as np

from ufm_coreg.execute import InProcessExecutor, make_executor
from ufm_coreg.execute.tasks import MatcherSpec, TileTask, close_cached_readers, run_tile_task
from ufm_coreg.geo.grid import GridSpec
from ufm_coreg.geo.raster import open_raster
from ufm_coreg.geo.tiling import lay_tiles


def _tasks(demo_pair, size=256, min_valid=0.5):
    mov, ref = open_raster(demo_pair.moving), open_raster(demo_pair.reference)
    grid = GridSpec.of_raster(ref)
    return [TileTask(t, (mov.path, (1,)), (ref.path, (1,)), grid, ("optical", "optical"), MatcherSpec("classical"),
                     min_valid) for t in lay_tiles(grid.width, grid.height, size)]


def test_tile_tasks_are_small_and_picklable(demo_pair):
    tasks = _tasks(demo_pair)
    blob = pickle.dumps(tasks)
    assert len(blob) < 8000 * len(tasks)  # paths and window specs, never pixels
    again = pickle.loads(blob)
    assert again[0].tile == tasks[0].tile and again[0].grid == tasks[0].grid


def test_in_process_results_in_order_with_matches_in_tile_pixels(demo_pair):
    tasks = _tasks(demo_pair)
    with InProcessExecutor() as ex:
        results = list(ex.map(run_tile_task, tasks))
    assert [r.tile_id for r in results] == [t.tile.id for t in tasks]
    for task, r in zip(tasks, results):
        assert r.status == "matched" and r.n_matches > 5
        assert r.valid_fraction > 0.9
        # keypoints are tile pixels: reference keypoints inside the tile, displacement ≈ S⁻¹ - id
        assert (r.keypoints1 >= 0).all() and (r.keypoints1 < 256).all()
        ref_xy = r.keypoints1 + [task.tile.col, task.tile.row]
        mov_xy = r.keypoints0 + [task.tile.col, task.tile.row]
        err = np.hypot(*(demo_pair.true_T(ref_xy) - mov_xy).T)
        assert np.median(err) < 0.3
    close_cached_readers()


def test_worker_skips_a_tile_with_too_little_valid_data(demo_pair, array_raster):
    import rasterio

    with rasterio.open(demo_pair.moving) as m:
        data = m.read(1)
        t = m.transform
    data[:, :400] = 0
    p = array_raster("holes.tif", data, transform=t, nodata=0)
    ref = open_raster(demo_pair.reference)
    grid = GridSpec.of_raster(ref)
    tile = lay_tiles(grid.width, grid.height, 256)[0]
    r = run_tile_task(TileTask(tile, (p, (1,)), (ref.path, (1,)), grid, ("optical", "optical"),
                               MatcherSpec("classical"), 0.5))
    assert r.status.startswith("skipped") and r.n_matches == 0 and r.valid_fraction == 0.0
    close_cached_readers()


def test_make_executor():
    assert make_executor(1).name == "in-process"
    ex = make_executor(2)
    assert ex.name == "local-pool" and ex.max_workers == 2
    ex.close()


def test_fit_cap_keeps_the_best_points_spread_evenly():
    from ufm_coreg.engine.gcps import cap_gcps
    from ufm_coreg.geo.gcps import GCPSet

    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 1000, (5000, 2))
    conf = rng.uniform(0.2, 1.0, 5000)
    g = GCPSet(ref, ref + 1.0, conf, np.full(5000, 0.25), np.zeros(5000, np.int64))
    grid = GridSpec("", (1.0, 0, 0, 0, -1.0, 0), 1000, 1000)
    capped, info = cap_gcps(g, 400, grid)
    assert 200 < len(capped) <= 400 and info["n_in"] == 5000 and info["n_out"] == len(capped)
    assert capped.confidence.mean() > conf.mean()  # the best of each cell
    h, _, _ = np.histogram2d(capped.ref_xy[:, 0], capped.ref_xy[:, 1], bins=4, range=[[0, 1000], [0, 1000]])
    assert h.min() > 0.5 * h.mean()  # spread over the whole area
    same, none = cap_gcps(g, 10000, grid)
    assert same is g and none is None
