"""The Dask executor on a real two-process LocalCluster: same GCPs and transform as in-process,
worker-side reads and matcher caches, errors, version check, lifecycle."""
from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("distributed")

from ufm_coreg.api import coregister  # noqa: E402
from ufm_coreg.errors import ConfigError  # noqa: E402
from ufm_coreg.execute.dask import DaskExecutor, coerce_executor, is_dask_client  # noqa: E402
from ufm_coreg.execute.tasks import MatcherSpec, TileTask, run_tile_task  # noqa: E402

RUN = dict(matcher="classical", tile_size=128)


def _worker_cache_state():
    import os

    from ufm_coreg.execute import tasks

    import cv2

    return {"pid": os.getpid(), "matchers": [id(m) for m in tasks._MATCHERS.values()],
            "readers": len(tasks._READERS), "cv2_threads": cv2.getNumThreads()}


def _assert_same_solution(a, b):
    assert len(a.gcps) == len(b.gcps) > 10
    for name in ("ref_xy", "mov_xy", "confidence", "tile_id"):
        np.testing.assert_array_equal(getattr(a.gcps, name), getattr(b.gcps, name))
    assert a.transform.kind == b.transform.kind
    assert a.transform.to_dict() == b.transform.to_dict()
    q = np.array([[0.0, 0.0], [191.5, 191.5], [383.0, 17.0]])
    np.testing.assert_array_equal(a.transform(q), b.transform(q))


def test_dask_cluster_gives_the_same_gcps_and_transform_as_in_process(pair, dask_client, tmp_path):
    local = coregister(pair.moving, pair.reference, output=tmp_path / "local.tif", **RUN)
    ex = DaskExecutor(dask_client)
    dist = coregister(pair.moving, pair.reference, output=tmp_path / "dask.tif", executor=ex, **RUN)
    _assert_same_solution(local, dist)
    assert local.report["matcher"]["executor"] == "in-process"
    assert dist.report["matcher"]["executor"] == "dask"
    # the recovered warp is the true one (so "the same" is not "the same nonsense")
    q = np.array([[60.0, 60.0], [320.0, 300.0]])
    assert np.abs(dist.transform(q) - pair.true_T(q)).max() < 0.2
    # both worker processes (not this one) built the matcher; the executor was not closed by the run
    states = dask_client.run(_worker_cache_state)
    assert len(states) == 2
    assert all(s["pid"] != os.getpid() for s in states.values())
    assert sum(len(s["matchers"]) for s in states.values()) >= 1
    # a worker that ran tiles uses its one thread for OpenCV too (2 workers on 2 cores: no oversubscription)
    assert all(s["cv2_threads"] == 1 for s in states.values() if s["matchers"])
    assert ex.client is dask_client and dask_client.status == "running"
    # the aligned rasters are identical too (the write happens once, in this process)
    import rasterio

    with rasterio.open(tmp_path / "local.tif") as a, rasterio.open(tmp_path / "dask.tif") as b:
        np.testing.assert_array_equal(a.read(), b.read())


def test_a_bare_client_is_accepted_as_executor_and_matchers_are_built_once_per_worker(pair, dask_client):
    first = coregister(pair.moving, pair.reference, executor=dask_client, **RUN)
    before = dask_client.run(_worker_cache_state)
    second = coregister(pair.moving, pair.reference, executor=dask_client, **RUN)
    after = dask_client.run(_worker_cache_state)
    _assert_same_solution(first, second)
    assert second.report["matcher"]["executor"] == "dask"
    for addr, state in after.items():  # the cached matcher object survived between runs
        if before[addr]["matchers"]:
            assert state["matchers"] == before[addr]["matchers"]
    # the workers closed the rasters they kept open during the run
    assert all(s["readers"] == 0 for s in after.values())


def test_map_keeps_task_order_and_reraises_worker_errors(pair, dask_client):
    from ufm_coreg.geo.grid import GridSpec
    from ufm_coreg.geo.raster import open_raster
    from ufm_coreg.geo.tiling import lay_tiles

    ref = open_raster(pair.reference)
    grid = GridSpec.of_raster(ref)
    tiles = lay_tiles(grid.width, grid.height, 128)
    tasks = [TileTask(t, (pair.moving, (1,)), (pair.reference, (1,)), grid, ("optical", "optical"),
                      MatcherSpec("classical"), 0.5) for t in tiles]
    ex = DaskExecutor(dask_client)
    results = list(ex.map(run_tile_task, tasks[::-1]))
    assert [r.tile_id for r in results] == [t.id for t in tiles[::-1]]
    local = run_tile_task(tasks[4])
    np.testing.assert_array_equal(results[len(tiles) - 1 - 4].keypoints0, local.keypoints0)
    # a user error raised in a worker comes back as the same exception type, with its exit code
    bad = [TileTask(tiles[0], (pair.moving, (1,)), (pair.reference, (1,)), grid, ("optical", "optical"),
                    MatcherSpec("nonexistent"), 0.5)]
    with pytest.raises(ConfigError, match="nonexistent") as info:
        list(ex.map(run_tile_task, bad))
    assert info.value.exit_code == 2
    assert list(ex.map(run_tile_task, [])) == []
    # a raster a worker cannot open: a one-line input error that says what the workers need
    from ufm_coreg.errors import InputError

    gone = [TileTask(tiles[0], ("/nonexistent/moving.tif", (1,)), (pair.reference, (1,)), grid,
                     ("optical", "optical"), MatcherSpec("classical"), 0.5)]
    with pytest.raises(InputError, match="every worker needs read access to the same paths"):
        list(ex.map(run_tile_task, gone))


def test_workers_on_another_version_are_refused(dask_client, monkeypatch):
    import ufm_coreg

    monkeypatch.setattr(ufm_coreg, "__version__", "99.0.0")
    with pytest.raises(ConfigError, match="runs ufm-coreg 0.1.0, this process 99.0.0"):
        DaskExecutor(dask_client)
    assert dask_client.status == "running"  # a client passed in is never closed


def test_coerce_executor():
    from ufm_coreg.execute import InProcessExecutor

    assert coerce_executor(None) is None
    ex = InProcessExecutor()
    assert coerce_executor(ex) is ex
    with pytest.raises(ConfigError, match="executor must be"):
        coerce_executor("tcp://127.0.0.1:8786")
    assert not is_dask_client(ex)
    with pytest.raises(ConfigError, match="one of client, scheduler or n_workers"):
        DaskExecutor(object(), n_workers=2)


def test_an_own_local_cluster_is_started_and_closed(pair):
    ex = DaskExecutor(n_workers=1)
    try:
        assert ex.n_workers == 1
        cluster, client = ex._cluster, ex.client
        envs = ex.check_workers()
        assert [e["ufm_coreg"] for e in envs.values()] == ["0.1.0"]
        r = coregister(pair.moving, pair.reference, executor=ex, **RUN)
        assert r.report["matcher"]["executor"] == "dask" and len(r.gcps) > 10
    finally:
        ex.close()
    assert client.status == "closed" and cluster.status.name == "closed"
    assert ex.client is None and ex._cluster is None


def test_an_unreachable_scheduler_is_a_one_line_config_error():
    with pytest.raises(ConfigError, match="could not reach the Dask scheduler at tcp://127.0.0.1:9"):
        DaskExecutor(scheduler="tcp://127.0.0.1:9", connect_timeout_s=2)


def _alloc_faults(n: int = 40, nbytes: int = 4 << 20) -> int:
    """Minor page faults of allocating, filling and freeing an array of ``nbytes`` ``n`` times."""
    import resource

    import numpy as np

    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(n):
        a = np.empty(nbytes, np.uint8)
        a.fill(1)
        del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


_FAULT_PROBE = """
import sys
sys.path.insert(0, {tests!r})
from test_dask_executor import _alloc_faults
from ufm_coreg.execute.dask import tune_malloc
_alloc_faults(2)
before = _alloc_faults()
assert tune_malloc() and tune_malloc()
_alloc_faults(2)
print(before, _alloc_faults())
"""


@pytest.mark.skipif(not os.path.exists("/lib/x86_64-linux-gnu/libc.so.6") and not os.path.exists("/lib64/libc.so.6"),
                    reason="glibc only")
def test_tune_malloc_undoes_the_trim_threshold_that_dask_sets():
    """Under MALLOC_TRIM_THRESHOLD_ (Dask's nanny sets 65536) every 4 MB array is a fresh, zero-filled
    mapping: ~1000 page faults each. After tune_malloc() the heap reuses it."""
    import subprocess
    import sys

    env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="65536")
    code = _FAULT_PROBE.format(tests=os.path.dirname(__file__))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    before, after = (int(v) for v in out.stdout.split())
    assert before > 40 * 250, (before, after)  # 4 MB = 1024 pages, faulted in anew on every allocation
    assert after < 40 * 20, (before, after)


def test_dask_workers_run_with_the_allocator_tuned(pair, dask_client):
    """The LocalCluster's workers start with Dask's MALLOC_TRIM_THRESHOLD_; after one task through the
    executor their allocator reuses memory (few page faults per 4 MB array)."""
    from ufm_coreg.geo.grid import GridSpec
    from ufm_coreg.geo.raster import open_raster
    from ufm_coreg.geo.tiling import lay_tiles

    envs = dask_client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
    assert set(envs.values()) == {"65536"}, envs  # what Dask does to its workers
    ref = open_raster(pair.reference)
    grid = GridSpec.of_raster(ref)
    tiles = lay_tiles(grid.width, grid.height, 128)
    tasks = [TileTask(t, (pair.moving, (1,)), (pair.reference, (1,)), grid, ("optical", "optical"),
                      MatcherSpec("classical"), 0.5) for t in tiles]
    list(DaskExecutor(dask_client).map(run_tile_task, tasks))
    state = dask_client.run(_worker_alloc_state)
    ran = {a: s for a, s in state.items() if s["ran_a_task"]}
    assert ran, state
    # every worker that ran a task reuses its heap: a handful of faults (the heap's growth), not ~1000
    # per 4 MB array as under Dask's setting (test above)
    assert all(s["tuned"] and s["faults"] < 40 * 20 for s in ran.values()), state


def _worker_alloc_state():
    from ufm_coreg.execute import dask as ex_dask
    from ufm_coreg.execute import tasks

    _alloc_faults(2)  # warm-up: the heap grows once
    return {"ran_a_task": bool(tasks._MATCHERS), "tuned": ex_dask._MALLOC_TUNED, "faults": _alloc_faults()}
