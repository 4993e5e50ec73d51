"""Stages 8-9: GCPs on the work grid, then masks, filters, de-duplication and the fit cap.

- :func:`collect_gcps`: every tile's matches as GCPs in work-grid pixels (the moving positions include
  the tile's ``moving_offset``, or go back through its ``moving_warp``).
- :func:`filter_gcps`: no GCP on a masked pixel (:func:`~ufm_coreg.engine.masks.drop_masked`), the
  staged filters (:func:`ufm_coreg.geo.filtering.filter_gcps`; a small scene thinned finer,
  :func:`small_scene_filter`), near-duplicates merged (:func:`ufm_coreg.geo.quality.independent_gcps`),
  a second motion and band-to-band parallax excluded
  (:func:`ufm_coreg.geo.filtering.exclude_second_motion`, :func:`ufm_coreg.geo.parallax.exclude_parallax`),
  at most ``max_points`` spread over the overlap for the fit (:func:`cap_gcps`).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import TooFewGCPsError
from ..geo.reasons import Reason
from .masks import drop_masked
from .state import RunState

__all__ = ["collect_gcps", "tile_gcps", "filter_gcps", "cap_gcps", "small_scene_filter"]


def collect_gcps(s: RunState) -> None:
    """Stage 8: ``raw``, the GCPs of every matched tile."""
    s.reporter.progress(0.76, "filtering GCPs and fitting the transform")
    s.raw = tile_gcps(s, s.results.values())
    s.kept = s.raw


def tile_gcps(s: RunState, results):
    """The GCPs of the tile results ``results`` (:class:`~ufm_coreg.execute.tasks.TileResult`) in
    work-grid pixels: the moving positions include the run's ``offset``, or go back through its tiles'
    ``moving_warp``."""
    from ..geo.gcps import GCPSet

    by_id = {t.id: t for t in s.selected}
    offset = s.offset
    if s.warp is None:
        sets = [GCPSet.from_match(r.match_result(), (by_id[r.tile_id].col, by_id[r.tile_id].row), r.tile_id,
                                  (by_id[r.tile_id].col + offset[0], by_id[r.tile_id].row + offset[1]))
                for r in results if r.n_matches]
    else:  # moving keypoints through the tiles' warp into the work grid's own frame
        from ..execute.tasks import moving_to_work
        from ..matching.base import MatchResult

        task_of = {t.tile.id: t for t in s.tasks}
        sets = []
        for r in results:
            if r.n_matches:
                m = r.match_result()
                moved = MatchResult(moving_to_work(task_of[r.tile_id], m.keypoints0), m.keypoints1, m.confidence,
                                    m.sigma2, m.extras)
                sets.append(GCPSet.from_match(moved, (by_id[r.tile_id].col, by_id[r.tile_id].row), r.tile_id,
                                              (0.0, 0.0)))
    return GCPSet.concat(sets)


def filter_gcps(s: RunState) -> None:
    """Stage 9: ``kept`` (the fit's GCPs), ``uncapped``, ``dedup`` and the GCP ``stages``; raises
    :class:`~ufm_coreg.errors.TooFewGCPsError` when the matcher found nothing."""
    from ..geo.filtering import exclude_second_motion, filter_gcps as staged_filters
    from ..geo.parallax import exclude_parallax
    from ..geo.quality import independent_gcps

    if s.n_raw == 0:
        raise TooFewGCPsError(Reason(
            "no_matches",
            f"the {s.matcher_name} matcher found no match in {len(s.results)} tiles; the images may not share "
            "content (wrong files, clouds, very different sensors): try another --matcher or set the modalities",
            n_tiles=len(s.results)))
    unmasked, mstage = drop_masked(s.raw, s.masks)
    s.kept, filt = staged_filters(unmasked, small_scene_filter(s.cfg.filter, s.grid))
    s.stages = ([mstage] if mstage else []) + (list(filt.get("stages", [])) if isinstance(filt, dict) else [])
    s.kept, s.dedup = independent_gcps(s.kept, s.cfg.quality.duplicate_radius_px)
    s.stages.append(s.dedup)
    s.kept, motion = exclude_second_motion(s.kept)
    if motion["found"]:  # clouds or parallax moving against the ground: the fit follows the ground
        s.stages.append(motion)
        dx, dy = motion["offset_px"]
        s.reporter.info(f"a second motion was found and excluded: {motion['n_excluded']} GCPs "
                        f"({100 * motion['share']:.0f} % of the weight) moving ({dx:+.2f}, {dy:+.2f}) px against "
                        f"the ground, over {100 * motion['area_fraction']:.0f} % of the GCPs' extent")
    s.kept, parallax = exclude_parallax(s.kept)
    if parallax["found"]:  # objects above the ground moving along one direction: the fit follows the ground
        s.stages.append(parallax)
        hp = parallax["height_px"]
        s.reporter.info(f"parallax was found and excluded: {parallax['n_excluded']} GCPs "
                        f"({100 * parallax['share']:.0f} % of the weight) moving along "
                        f"({parallax['direction'][0]:+.2f}, {parallax['direction'][1]:+.2f}) by {hp['min']:+.2f} to "
                        f"{hp['max']:+.2f} px against the ground")
    s.uncapped = s.kept
    s.kept, cap = cap_gcps(s.kept, s.fit_cfg.max_points, s.grid)
    if cap:
        s.stages.append(cap)


def cap_gcps(gcps, max_points: int, grid) -> tuple[Any, dict | None]:
    """At most ``max_points`` GCPs: the best (``confidence / sigma2``) per cell of a grid whose cell
    grows until few enough cells are occupied, so the subset stays spread over the overlap."""
    from ..geo.filtering import best_per_cell

    n = len(gcps)
    if n <= max_points:
        return gcps, None
    score = gcps.weights()
    cell = max(1.0, float(np.sqrt(grid.width * grid.height / max_points)))
    while True:
        mask = best_per_cell(gcps.ref_xy, score, cell)
        if mask.sum() <= max_points:
            break
        cell *= 1.25
    return gcps.subset(mask), {"name": "fit cap", "n_in": n, "n_out": int(mask.sum()), "cell_px": cell,
                               "max_points": max_points}


def small_scene_filter(filter_cfg, grid):
    """The GCP filter of a scene smaller than 8 thinning cells a side: thinned at an eighth of its
    smaller side (at least the pair search's template step), so that a 120-px patch keeps enough
    GCPs for more than a shift; larger scenes keep ``thin_cell_px``."""
    from dataclasses import replace

    from ..matching.pair_search import DENSE_STEP

    cell = filter_cfg.thin_cell_px
    small = max(float(DENSE_STEP), min(grid.width, grid.height) / 8.0)
    return replace(filter_cfg, thin_cell_px=small) if 0 < small < cell else filter_cfg
