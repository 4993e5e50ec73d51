"""Stages 5-7: the displacement search, the tile matching, the pair-level search.

- :func:`search_offset`: with ``--rotation-search``, the moving image matched rotated on the coarse
  grid (:mod:`ufm_coreg.rotation`; a winning angle becomes every tile's ``moving_warp``); otherwise
  the coarse search (:mod:`ufm_coreg.coarse`): one displacement for the whole overlap, every tile's
  ``moving_offset`` when confident and large enough.
- :func:`match_tiles`: one :class:`~ufm_coreg.execute.tasks.TileTask` per selected tile, run by the
  executor in rounds (progress and cancellation between rounds).
- :func:`search_pairs`: a UFM tile that found too little (on a scene of one tile: the scene), or
  whose median displacement disagrees with its neighbouring tiles'
  (:func:`ufm_coreg.geo.filtering.neighbour_disagreement`), is matched again as one pair with the
  matcher's full cascade and dense templates (:mod:`ufm_coreg.matching.pair_search`); a matcher that
  failed on every tile ends the run.
"""
from __future__ import annotations

from dataclasses import replace

from ..errors import CoregistrationError
from ..geo.reasons import Reason
from ..progress import Stage, check_cancelled
from .masks import drop_masked, screened_pair, task_masks
from .state import RunState

__all__ = ["search_offset", "match_tiles", "search_pairs", "MAX_DISAGREEING_TILES"]

#: at most this many tiles whose matches disagree with their neighbours are searched again at pair
#: level (the most disagreeing first), besides the tiles that found too little
#: (:data:`~ufm_coreg.matching.pair_search.MAX_RESEARCHED_TILES`)
MAX_DISAGREEING_TILES = 4


def search_offset(s: RunState) -> None:
    """Stage 5: ``rotation``, ``warp``, ``coarse`` and ``offset``."""
    from ..coarse import coarse_offset

    mcfg, reporter = s.cfg.matching, s.reporter
    mov_side, ref_side = (s.mov.path, s.mov_bands), (s.ref.path, s.ref_bands)
    reporter.progress(0.02, "coarse search")
    check_cancelled(reporter)
    if mcfg.rotation_search:
        # asked for: the moving image matched rotated on the coarse grid first (ufm_coreg.rotation)
        from ..rotation import search_rotation

        s.rotation = search_rotation(mov_side, ref_side, s.grid, s.modalities, mcfg.max_shift,
                                     mcfg.rotation_step, s.masks)
        reporter.info(f"rotation search ({s.rotation['seconds']:.1f} s): {s.rotation['reason']}")
        if s.rotation["applied"]:
            s.warp = tuple(tuple(row) for row in s.rotation["warp"])
        s.timer.lap("rotation")
    if s.warp is None:
        s.coarse = coarse_offset(mov_side, ref_side, s.grid, s.modalities, mcfg.max_shift, mcfg.coarse_search,
                                 s.masks)
    else:  # the rotation search's warp holds the displacement too
        s.coarse = {"mode": mcfg.coarse_search, "applied": False, "offset": [0, 0],
                    "reason": "not run: the rotation search's warp includes the displacement"}
    if s.warp is None and mcfg.coarse_search != "off" and screened_pair(s.masks, s.modalities):
        from ..coarse import screened_offset

        s.coarse = screened_offset(mov_side, ref_side, s.grid, s.modalities, s.masks, s.coarse)
    s.offset = tuple(s.coarse["offset"])
    if s.coarse["applied"]:
        reporter.info(f"coarse search: {s.coarse['reason']}")
    s.timer.lap("coarse")


def _tile_tasks(s: RunState) -> list:
    from ..execute.tasks import TileTask

    screened = screened_pair(s.masks, s.modalities)
    tasks = [TileTask(t, (s.mov.path, s.mov_bands.bands), (s.ref.path, s.ref_bands.bands), s.grid, s.modalities,
                      s.spec, s.min_valid_of[t.id], "bilinear", s.cfg.input.gdal_cache_mb,
                      task_masks(s.masks, t, s.offset), s.offset, screened=screened)
             for t in s.selected]
    if screened:
        s.reporter.info("clouds on a thermal/reflective pair: the tiles are matched by masked correlation "
                        "over the pixels clear in both")
    if s.warp is not None:
        # read through the rotation found; a moving mask then applies to the GCPs only (masks.drop_masked)
        tasks = [replace(t, moving_warp=s.warp, masks=(None, t.masks[1])) for t in tasks]
    return tasks


def match_tiles(s: RunState) -> None:
    """Stage 6: ``tasks`` and their ``results`` (tile id -> TileResult)."""
    from ..execute import make_executor
    from ..execute.dask import coerce_executor
    from ..execute.groups import flatten_results, plan_rounds

    s.tasks = tasks = _tile_tasks(s)
    # a bare dask.distributed.Client becomes a DaskExecutor (ufm_coreg.execute.dask)
    executor = coerce_executor(s.executor) if s.executor is not None else None
    own_executor = executor is None
    ex = make_executor(s.cfg.tiling.workers, s.cfg.input.gdal_cache_mb) if own_executor else executor
    s.executor_name = getattr(ex, "name", type(ex).__name__)
    match_stage = Stage(s.reporter, 0.03, 0.75)
    try:
        # one task per tile, or groups of tiles for one batched GPU call (ufm_coreg.execute.groups)
        tile_fn, rounds = plan_rounds(tasks, s.spec, ex, s.cfg.tiling.batch_size)
        done = 0
        for batch in rounds:
            check_cancelled(s.reporter)
            for res in flatten_results(ex.map(tile_fn, batch)):
                s.results[res.tile_id] = res
                done += 1
            match_stage.progress(done / len(tasks), f"matched {done}/{len(tasks)} tiles")
        check_cancelled(s.reporter)
    finally:
        if own_executor:
            ex.close()
        elif callable(getattr(ex, "release_readers", None)):
            ex.release_readers()  # rasters a cluster's workers kept open for this run
    s.timer.lap("match")


def search_pairs(s: RunState) -> None:
    """Stage 7: ``pair_searched`` (and better ``results`` for the tiles searched again); the
    warning for tiles the matcher failed on."""
    from ..matching.pair_search import MAX_RESEARCHED_TILES, needs_pair_search

    results = s.results
    # only for UFM, whose scene tiles run without its pair-level cascade (the scene preset); the other
    # matchers match a tile as they match a pair (dense templates added to a classical run turned an
    # unmatchable S1 VH / clouded S2 NIR pair into "aligned": tests/trust/test_refusals.py)
    # (a screened pair's tiles are matched by masked correlation, the matcher does not see them)
    if s.matcher_name == "ufm" and s.spec.instance is None and not any(t.screened for t in s.tasks):
        few = sorted((t for t in s.tasks if needs_pair_search(results.get(t.tile.id), t.min_valid)),
                     key=lambda t: -results[t.tile.id].valid_fraction)[:MAX_RESEARCHED_TILES]
        for t in few:
            old = results[t.tile.id]
            new = _research(s, t, f"{old.n_matches} matches")
            _record(s, old, new, new.n_matches > old.n_matches, why="few matches")
        _research_disagreeing(s, {t.tile.id for t in few})
    if s.pair_searched:
        s.timer.lap("pair search")

    failed = [r for r in results.values() if r.status.startswith("failed")]
    if failed:
        s.warn(Reason("tiles_failed", f"{len(failed)} of {len(results)} tiles failed in the matcher "
                      f"(first: {failed[0].status})", n_failed=len(failed), n_tiles=len(results)))
        if len(failed) == len(results):
            raise CoregistrationError(
                f"the {s.matcher_name} matcher failed on every tile ({failed[0].status}); try another --matcher"
            )


def _research(s: RunState, task, what: str):
    """Tile ``task`` matched again at pair level (:func:`~ufm_coreg.matching.pair_search.research_tile`);
    ``what``: why, for the progress message."""
    from ..matching.pair_search import research_tile

    check_cancelled(s.reporter)
    s.reporter.progress(0.75, f"pair-level search of tile {task.tile.id} ({what})")
    return research_tile(task, s.pair_spec)


def _record(s: RunState, old, new, kept: bool, **entry) -> None:
    """The tile's entry of ``pair_searched`` (why it was searched, its match counts, whether the new
    result replaced the tile's, the search's own report); the new result kept when ``kept``."""
    if kept:
        s.results[new.tile_id] = new
    s.pair_searched.append({"tile_id": new.tile_id, "why": entry.pop("why"), "n_before": old.n_matches,
                            "n_after": new.n_matches, **entry, "kept": bool(kept),
                            **new.extras.get("pair_search", {})})


def _research_disagreeing(s: RunState, searched: set) -> None:
    """The tiles whose median displacement disagrees with their neighbours'
    (:func:`ufm_coreg.geo.filtering.neighbour_disagreement`, on the GCPs the masks leave), at most
    :data:`MAX_DISAGREEING_TILES` not searched yet, matched again at pair level. The new result is kept
    when it agrees with the neighbours' prediction (within the tile's limit), or has more matches and
    comes closer to it by more than the limit."""
    import numpy as np

    from ..geo.filtering import neighbour_disagreement, tile_medians
    from .gcps import tile_gcps

    cfg = s.cfg.filter
    test = neighbour_disagreement(drop_masked(tile_gcps(s, s.results.values()), s.masks)[0], cfg)
    task_of = {t.tile.id: t for t in s.tasks}
    for tid in [t for t in test["disagreeing"] if t not in searched][:MAX_DISAGREEING_TILES]:
        row, old = test["tiles"][tid], s.results[tid]
        new = _research(s, task_of[tid], f"{row['deviation_px']:.1f} px from its neighbours' displacement")
        med = tile_medians(drop_masked(tile_gcps(s, [new]), s.masks)[0], cfg).get(tid)
        dev = None if med is None else float(np.hypot(*(med["median"] - np.asarray(row["prediction_px"]))))
        # agrees now; or comes closer by more than the limit (no noise) and has more matches
        kept = dev is not None and (dev <= row["limit_px"] or (dev < row["deviation_px"] - row["limit_px"]
                                                                and new.n_matches > old.n_matches))
        _record(s, old, new, kept, why="disagrees with neighbours", deviation_px=round(row["deviation_px"], 3),
                limit_px=round(row["limit_px"], 3), deviation_after_px=None if dev is None else round(dev, 3))
