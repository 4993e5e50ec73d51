"""GPU path, tested without a GPU: the automatic batch size from a mocked CUDA memory figure, the
out-of-memory retry, and tile groups (several tiles per executor task, same results as one by one).

No CUDA device is available where these tests were written: the CUDA calls are mocked, so these
tests check the logic, not a real card.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ufm_coreg.execute.groups import (GPU_GROUP_TILES, executor_workers, flatten_results, plan_rounds,  # noqa: E402
                                      run_tile_group, tile_group_size)
from ufm_coreg.execute.tasks import MatcherSpec, TileTask, close_cached_readers, run_tile_task  # noqa: E402
from ufm_coreg.matching.ufm import (CPU_BATCH_SIZE, PRESETS, Matcher, auto_batch_size,  # noqa: E402
                                    cuda_free_bytes)

NO_REFINE = dataclasses.replace(PRESETS["pair"], refine=None)

GB = 2**30


class FakeUFM(torch.nn.Module):
    """Two fixed matches per pair; records the batch of every call; can refuse large batches as OOM."""

    modalities = ["optical", "sar"]

    def __init__(self, oom_above: int | None = None):
        super().__init__()
        self.batches = []
        self.oom_above = oom_above

    def match(self, img0, img1, modalities, mask0, mask1, threshold=None, max_matches=None):
        b = img0.shape[0]
        if self.oom_above is not None and b > self.oom_above:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        self.batches.append(b)
        _fake_cuda.allocated_peak = _fake_cuda.base + b * _fake_cuda.per_pair
        k0 = torch.tensor([[3.5, 3.5], [11.5, 19.5]]).repeat(b, 1)
        return {"kpts0": k0, "kpts1": k0 + 1.0, "conf": torch.full((2 * b,), 0.9), "sigma2": torch.ones(2 * b),
                "b_ids": torch.arange(b).repeat_interleave(2)}


class _FakeCuda:
    free = 10 * GB
    reserved = 1 * GB
    base = 0.5 * GB
    per_pair = 1 * GB
    allocated_peak = 0.0


_fake_cuda = _FakeCuda()


@pytest.fixture
def mocked_cuda(monkeypatch):
    """torch.cuda memory queries answering from ``_fake_cuda`` (10 GB free, 1 GB per pair)."""
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (int(_fake_cuda.free), int(16 * GB)))
    monkeypatch.setattr(torch.cuda, "memory_reserved", lambda device=None: int(_fake_cuda.reserved))
    monkeypatch.setattr(torch.cuda, "memory_allocated", lambda device=None: int(_fake_cuda.base))
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda device=None: int(_fake_cuda.allocated_peak))
    monkeypatch.setattr(torch.cuda, "reset_peak_memory_stats", lambda device=None: None)
    monkeypatch.setattr(torch.cuda, "empty_cache", lambda: None)
    return _fake_cuda


def test_auto_batch_size_arithmetic():
    assert auto_batch_size(10 * GB, 1 * GB) == 6  # 60 % of the free memory
    assert auto_batch_size(10 * GB, 1 * GB, fraction=0.95) == 9
    assert auto_batch_size(0.5 * GB, 1 * GB) == 1  # never below one pair
    assert auto_batch_size(1000 * GB, 1 * GB) == 64  # capped
    assert auto_batch_size(1000 * GB, 1 * GB, max_batch=8) == 8
    assert auto_batch_size(1 * GB, 0) == 64


def test_cuda_free_bytes_counts_the_allocators_unused_cache(mocked_cuda):
    # driver free 10 GB + (reserved 1 GB - allocated 0.5 GB)
    assert cuda_free_bytes("cuda") == int(10.5 * GB)


def test_auto_batch_probes_one_pair_then_fills_the_free_memory(mocked_cuda):
    fake = FakeUFM()
    m = Matcher(fake, preset=NO_REFINE, device="cpu")  # no GPU here: pretend the CUDA auto path is on
    assert m.batch_size == CPU_BATCH_SIZE and not m.auto_batch
    m.auto_batch = True
    img = np.ones((32, 32), np.float32)
    out = m.match_batch([(img, img)] * 15, ("optical", "sar"))
    # probe: 1 pair, measured 1 GB per pair; then floor(0.6 * 10.5 GB / 1 GB) = 6 pairs per call
    assert fake.batches == [1, 6, 6, 2]
    assert len(out) == 15 and all(len(r) == 2 for r in out)
    np.testing.assert_allclose(out[14].keypoints1, [[4.5, 4.5], [12.5, 20.5]])
    # a second call reuses the measured size for that image shape (no new probe)
    fake.batches.clear()
    m.match_batch([(img, img)] * 7, ("optical", "sar"))
    assert fake.batches == [6, 1]


def test_out_of_gpu_memory_halves_the_batch_and_retries():
    fake = FakeUFM(oom_above=2)
    m = Matcher(fake, preset=NO_REFINE, device="cpu", batch_size=8)
    img = np.ones((32, 32), np.float32)
    out = m.match_batch([(img, img)] * 5, ("optical", "sar"))
    assert fake.batches == [2, 2, 1] and len(out) == 5 and all(len(r) == 2 for r in out)
    single = FakeUFM(oom_above=0)
    with pytest.raises(torch.cuda.OutOfMemoryError):
        Matcher(single, preset=NO_REFINE, device="cpu", batch_size=4).match(img, img, ("optical", "sar"))


# --------------------------------------------------------------------------------------------------
# tile groups
# --------------------------------------------------------------------------------------------------


def _tasks(pair, size=128, spec=None):
    from ufm_coreg.geo.grid import GridSpec
    from ufm_coreg.geo.raster import open_raster
    from ufm_coreg.geo.tiling import lay_tiles

    ref = open_raster(pair.reference)
    grid = GridSpec.of_raster(ref)
    return [TileTask(t, (pair.moving, (1,)), (pair.reference, (1,)), grid, ("optical", "optical"),
                     spec or MatcherSpec("classical"), 0.5) for t in lay_tiles(grid.width, grid.height, size)]


def test_a_tile_group_gives_the_same_results_as_tile_by_tile(pair):
    tasks = _tasks(pair)
    one = [run_tile_task(t) for t in tasks]
    group = run_tile_group(tasks)
    assert [r.tile_id for r in group] == [t.tile.id for t in tasks]
    for a, b in zip(one, group):
        assert a.status == b.status == "matched"
        np.testing.assert_array_equal(a.keypoints0, b.keypoints0)
        np.testing.assert_array_equal(a.keypoints1, b.keypoints1)
        np.testing.assert_array_equal(a.confidence, b.confidence)
    close_cached_readers()


def test_a_group_with_a_failing_batch_falls_back_to_tile_by_tile(pair):
    class Flaky:
        name = "flaky"

        def match(self, a, b, modalities=None, mask0=None, mask1=None):
            from ufm_coreg.matching.classical import ClassicalMatcher

            return ClassicalMatcher().match(a, b, modalities, mask0, mask1)

        def match_batch(self, pairs, modalities=None, masks=None):
            raise RuntimeError("batched kernel broke")

    tasks = _tasks(pair, spec=MatcherSpec("flaky", instance=Flaky()))[:3]
    res = run_tile_group(tasks)
    assert [r.status for r in res] == ["matched"] * 3
    close_cached_readers()


def test_plan_rounds_groups_tiles_only_for_ufm_on_cuda(pair):
    from ufm_coreg.execute import InProcessExecutor

    tasks = _tasks(pair, size=64)  # 36 tiles
    ex = InProcessExecutor()
    fn, rounds = plan_rounds(tasks, MatcherSpec("classical"), ex, 8)
    assert fn is run_tile_task and [len(r) for r in rounds] == [8, 8, 8, 8, 4]
    assert tile_group_size(MatcherSpec("ufm", device="cpu"), ex) == 1
    assert tile_group_size(MatcherSpec("ufm", device="cuda"), ex) == GPU_GROUP_TILES

    class FourGpuWorkers:
        n_workers = 4

        def has_cuda(self):
            return True

    fn, rounds = plan_rounds(tasks, MatcherSpec("ufm", device="auto"), FourGpuWorkers(), 8)
    assert fn is run_tile_group
    assert [len(u) for r in rounds for u in r] == [16, 16, 4]  # groups of 16 tiles, all in one round
    assert len(rounds) == 1 and executor_workers(FourGpuWorkers()) == 4
    flat = [t.tile.id for r in rounds for u in r for t in u]
    assert flat == [t.tile.id for t in tasks]
    assert list(flatten_results([[1, 2], 3, [4]])) == [1, 2, 3, 4]


def test_cpu_threads_follow_omp_num_threads(monkeypatch):
    """On a Dask worker (OMP_NUM_THREADS=1) N worker processes must not each start N torch threads."""
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        Matcher(FakeUFM(), device="cpu")
        assert torch.get_num_threads() == 1
        Matcher(FakeUFM(), device="cpu", threads=2)
        assert torch.get_num_threads() == 2  # an explicit choice wins
    finally:
        torch.set_num_threads(before)
