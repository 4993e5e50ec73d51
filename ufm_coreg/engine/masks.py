"""Stage 4: the work-grid masks (mask files, QA bands, the cloud screen; :mod:`ufm_coreg.geo.masks`).

Masked pixels never give GCPs: the tile tasks carry their window of each mask (:func:`task_masks`),
masked pixels do not count against ``--min-valid`` (:func:`task_min_valid`: that threshold is about
the rasters' own data), and :func:`drop_masked` removes any GCP on a masked pixel whatever the
matcher did with the masks.
"""
from __future__ import annotations

import numpy as np

from .state import RunState

__all__ = ["prepare_masks", "build_masks", "task_min_valid", "task_masks", "drop_masked", "screened_pair"]


def prepare_masks(s: RunState) -> None:
    """Stage 4: ``masks`` (None when none is configured) and ``min_valid_of`` for the selected tiles."""
    sides = {"moving": (s.mov.path, s.mov_bands.bands, s.sides["moving"].name),
             "reference": (s.ref.path, s.ref_bands.bands, s.sides["reference"].name)}
    s.masks = build_masks(s.cfg.masks, s.grid, sides, s.scratch)
    s.min_valid_of = task_min_valid(s.masks, s.selected, s.cfg.tiling.min_valid)
    s.timer.lap("masks")


def screened_pair(masks, modalities) -> bool:
    """Whether the tiles are matched by masked correlation over the pixels clear in both
    (:func:`~ufm_coreg.matching.structural.screened_correlation`): a thermal band against a reflective
    one whose clouds the cloud screen masked. The matchers see a mask's outline as structure of
    either image, and the thermal band's clouds (cold, seen from another angle) as ground."""
    from ..geo.masks import reflective_thermal_pair

    if masks is None or not masks.any() or not reflective_thermal_pair(modalities):
        return False
    return any(src.get("kind") == "cloud screen" and "skipped" not in src
               for role in ("moving", "reference") for src in masks.report.get(role, {}).get("sources", []))


def build_masks(mask_cfg, grid, sides: dict, scratch):
    """:class:`~ufm_coreg.geo.masks.WorkMasks` for ``sides`` (role -> (path, bands, modality)), or
    None when no mask is configured. The mask rasters go to ``scratch`` (a folder the caller removes)."""
    if mask_cfg is None or not mask_cfg.any():
        return None
    from ..geo.masks import build_work_masks

    return build_work_masks(mask_cfg, grid, sides, scratch)


def task_min_valid(masks, tiles, min_valid: float) -> dict:
    """tile id -> the ``min_valid`` a worker applies to the tile's valid fraction once masks are
    ANDed in: ``min_valid × (unmasked share of the tile)``, so a cloudy tile is still matched on
    its clear part."""
    if masks is None or not masks.any():
        return {t.id: min_valid for t in tiles}
    from ..geo.masks import read_mask_window

    out = {}
    for t in tiles:
        free = np.ones((t.height, t.width), bool)
        for role in ("moving", "reference"):
            p = masks.path(role)
            if p:
                free &= read_mask_window(p, t.window)
        out[t.id] = float(min_valid * free.mean())
    return out


def task_masks(masks, tile, moving_offset=(0, 0)) -> tuple:
    """``(moving, reference)`` masks a tile task carries: the tile's window of each side's work-grid
    mask as a :class:`~ufm_coreg.geo.masks.MaskWindow` (None where a side has no mask; the moving
    one displaced by ``moving_offset``, the task's), so a worker on another machine never needs the
    temporary mask rasters of this process."""
    if masks is None or not masks.any():
        return (None, None)
    from rasterio.windows import Window

    from ..geo.masks import MaskWindow

    w = tile.window
    dx, dy = (int(v) for v in moving_offset)
    wins = {"moving": Window(w.col_off + dx, w.row_off + dy, w.width, w.height), "reference": w}
    return tuple(MaskWindow.from_file(masks.path(role), wins[role]) if masks.path(role) else None
                 for role in ("moving", "reference"))


def drop_masked(gcps, masks):
    """``(gcps on unmasked pixels, stage dict or None)``: reference positions are checked against
    the reference mask, moving positions against the moving mask (both on the work grid)."""
    if masks is None or not masks.any() or not len(gcps):
        return gcps, None
    from ..geo.masks import valid_at

    keep = np.ones(len(gcps), bool)
    for role, xy in (("moving", gcps.mov_xy), ("reference", gcps.ref_xy)):
        p = masks.path(role)
        if p:
            keep &= valid_at(p, xy)
    n = len(gcps)
    return gcps.subset(keep), {"name": "masks", "in": n, "out": int(keep.sum()), "n_in": n, "n_out": int(keep.sum())}
