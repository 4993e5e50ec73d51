"""Tile groups: several tiles per executor task, so a GPU matcher sees them in one batched call.

On a CPU every tile is its own task (:func:`~ufm_coreg.execute.tasks.run_tile_task`): the executor
spreads them over processes. With the learned matcher on a CUDA GPU the network is faster on a
batch of tiles, so the engine hands each worker a *group* of tiles (:func:`run_tile_group`): the
worker reads every window of the group, calls ``matcher.match_batch`` once, and the UFM
:class:`~ufm_coreg.matching.ufm.Matcher` splits the group into network batches sized to the card's
free memory (``batch_size="auto"``). The results are the same as tile by tile (one
:class:`~ufm_coreg.execute.tasks.TileResult` per tile, in task order).

:func:`plan_rounds` decides, for a run: the function the executor maps, the work units (tasks or
groups of tasks) and how they are cut into rounds (progress and cancellation are checked between
rounds). :func:`flatten_results` turns what the executor yields back into tile results.
"""
from __future__ import annotations

import logging
import time
from typing import Any, Callable, Iterable

log = logging.getLogger(__name__)

__all__ = ["GPU_GROUP_TILES", "run_tile_group", "tile_group_size", "plan_rounds", "flatten_results",
           "executor_workers"]

#: tiles per executor task when the learned matcher runs on a CUDA GPU
GPU_GROUP_TILES = 16


def run_tile_group(tasks: list) -> list:
    """Run a group of :class:`~ufm_coreg.execute.tasks.TileTask` (one matcher spec, one modality
    pair) with one ``match_batch`` call; returns one ``TileResult`` per task, in order.

    Tiles with too little valid data are skipped exactly as :func:`run_tile_task` does. When the
    batched call fails (other than a :class:`~ufm_coreg.errors.UfmError`), every tile of the group
    is run on its own so that one bad tile does not sink the others.
    """
    from ..errors import UfmError
    from ..geo.raster import gdal_env
    from ..matching.base import drop_invalid
    from .tasks import TileResult, _matcher, read_tile_pair, run_tile_task

    tasks = list(tasks)
    if not tasks:
        return []
    if len(tasks) == 1:
        return [run_tile_task(tasks[0])]
    results: list = [None] * len(tasks)
    todo, pairs, masks, valids, t_read = [], [], [], [], []
    for k, task in enumerate(tasks):
        t0 = time.perf_counter()
        with gdal_env(task.gdal_cache_mb):
            mov, mov_valid, ref, ref_valid = read_tile_pair(task)
        dt = time.perf_counter() - t0
        both = mov_valid & ref_valid
        frac = float(both.mean()) if both.size else 0.0
        if frac < task.min_valid:
            results[k] = TileResult(task.tile.id, f"skipped: {frac:.0%} valid, below min_valid {task.min_valid:.0%}",
                                    frac, seconds_read=dt)
            continue
        todo.append(k)
        pairs.append((mov, ref))
        masks.append((mov_valid, ref_valid))
        valids.append(frac)
        t_read.append(dt)
    if not todo:
        return results
    first = tasks[todo[0]]
    matcher = _matcher(first.matcher)
    t1 = time.perf_counter()
    try:
        mods = [tuple(tasks[k].modalities) for k in todo]
        outs = matcher.match_batch(pairs, modalities=mods[0] if len(set(mods)) == 1 else mods, masks=masks)
    except UfmError:
        raise
    except Exception as exc:  # isolate the bad tile: run the group tile by tile
        log.warning("a batched call of %d tiles failed (%s: %s); matching them one by one", len(todo),
                    type(exc).__name__, exc)
        for k in todo:
            results[k] = run_tile_task(tasks[k])
        return results
    per_tile = (time.perf_counter() - t1) / len(todo)
    for j, k in enumerate(todo):
        mov_valid, ref_valid = masks[j]
        res = drop_invalid(outs[j], mov_valid, ref_valid)
        extras = {a: b for a, b in (res.extras or {}).items() if isinstance(b, (int, float, str, bool, list))}
        results[k] = TileResult(tasks[k].tile.id, "matched" if len(res) else "no matches", valids[j],
                                res.keypoints0, res.keypoints1, res.confidence, res.sigma2, t_read[j], per_tile,
                                extras)
    return results


def executor_workers(executor) -> int:
    """How many tasks ``executor`` runs at once (1 when it does not say)."""
    for attr in ("n_workers", "max_workers"):
        v = getattr(executor, attr, None)
        if isinstance(v, int) and v > 0:
            return v
    return 1


def _cuda_visible(spec, executor) -> bool:
    if spec.device == "cpu":
        return False
    if spec.device == "cuda" or str(spec.device).startswith("cuda:"):
        return True
    has = getattr(executor, "has_cuda", None)
    if callable(has):  # a remote cluster: ask the workers
        return bool(has())
    import torch

    return bool(torch.cuda.is_available())


def tile_group_size(spec, executor) -> int:
    """Tiles per executor task: :data:`GPU_GROUP_TILES` for the learned matcher on a CUDA GPU, else 1."""
    name = spec.name if spec.instance is None else getattr(spec.instance, "name", "")
    if name != "ufm":
        return 1
    return GPU_GROUP_TILES if _cuda_visible(spec, executor) else 1


def plan_rounds(tasks: list, spec, executor, batch_size: int) -> tuple[Callable[[Any], Any], list[list]]:
    """``(fn, rounds)``: map ``fn`` over each round's units with the executor, one round at a time.

    With groups of one tile, ``fn`` is ``run_tile_task`` and the units are the tasks; otherwise
    ``fn`` is :func:`run_tile_group` and the units are lists of tasks. A round holds at least
    ``batch_size`` tiles and enough units to keep every worker of the executor busy.
    """
    from .tasks import run_tile_task

    group = tile_group_size(spec, executor)
    workers = executor_workers(executor)
    if group <= 1 or any(t.screened for t in tasks):  # screened tiles never reach the matcher
        fn, units = run_tile_task, list(tasks)
    else:
        fn, units = run_tile_group, [list(tasks[i: i + group]) for i in range(0, len(tasks), group)]
        log.info("matching %d tiles in groups of %d (CUDA)", len(tasks), group)
    per_round = max(1, -(-max(int(batch_size), group * workers) // group))
    per_round = max(per_round, workers)
    rounds = [units[i: i + per_round] for i in range(0, len(units), per_round)]
    return fn, rounds


def flatten_results(outputs: Iterable) -> Iterable:
    """Tile results from what the executor yields (a result, or a list of them for a group)."""
    for out in outputs:
        if isinstance(out, list):
            yield from out
        else:
            yield out
