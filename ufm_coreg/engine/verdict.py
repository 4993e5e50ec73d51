"""Stage 12: the verdict, where the run is decided: aligned, aligned with warnings, or refused.

:func:`decide` measures the evidence the GCPs alone cannot give (image similarity before and after
``T`` on a few tiles and the content check's windows, :func:`similarity_samples`), asks
:func:`ufm_coreg.geo.quality.assess` for the verdict (:func:`judge`; every threshold is a
:class:`~ufm_coreg.geo.quality.QualityConfig` field), and sets what the output is written with:
``T``, the identity ("already aligned"), ``T`` anyway under ``--force``, or nothing. A run that
could not fit anything gets its refused verdict from :func:`refuse_unfitted`. Both build the report
(:mod:`ufm_coreg.engine.report`); :func:`refusal_error` is the exception a refused run raises.
"""
from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from ..errors import RefusedError, TooFewGCPsError
from ..geo.reasons import Reason
from .report import build_report, tile_rows
from .result import CoregResult
from .state import REPORTED, RunState

log = logging.getLogger(__name__)

__all__ = ["decide", "content_window", "refuse_unfitted", "refusal_error", "suggestion_context", "similarity_samples",
           "peak_search_px", "judge", "refused", "refusal_message"]

#: the reason code of a refusal for too few independent GCPs (raised as TooFewGCPsError, not RefusedError)
FEW_GCPS_CODE = "few_independent_gcps"


def suggestion_context(s: RunState) -> dict:
    """What :func:`ufm_coreg.geo.quality.suggest` needs besides the verdict (without ``tiles``)."""
    warp, offset = s.warp, s.offset
    return {"max_shift": dict(s.spec.options).get("max_shift"), "modalities": list(s.modalities),
            "modality_sources": {"moving": s.sides["moving"].source, "reference": s.sides["reference"].source},
            "matcher": s.matcher_name, "masks": bool(s.masks and s.masks.any()), "work_res": s.grid.res,
            "coarse": s.coarse, "rotation": s.rotation,
            "rotation_deg": s.rotation["rotation_deg"] if warp is not None else 0.0,
            "global_shifts": [] if warp is not None else
            [[g[0] + offset[0], g[1] + offset[1]] for g in
             (r.extras.get("global_shift") for r in s.results.values()) if isinstance(g, list)]}


def decide(s: RunState) -> None:
    """Stage 12: ``verdict``, ``applied``, ``tile_rows`` and ``report``."""
    qcfg, reporter = s.cfg.quality, s.reporter
    reporter.progress(0.78, "checking the evidence")
    sims = similarity_samples(s.tasks, s.final, s.T, s.grid, s.modalities, qcfg.similarity_tiles, qcfg.similarity,
                              window_px=content_window(s))
    s.tile_rows = tile_rows(s, s.final)
    prior = list(s.warnings)
    from ..geo.quality import outlier_survival

    v = s.verdict = judge(s.final, s.T, qcfg, s.coverage, s.modalities, s.n_raw, s.dedup, sims, prior,
                          {**suggestion_context(s), "tiles": s.tile_rows}, inlier_ratio=outlier_survival(s.stages),
                          tile_gcps=s.uncapped if len(s.uncapped) > len(s.kept) else None)
    for w in v.warnings[len(prior):]:
        log.warning(w, extra=REPORTED)
        reporter.warning(w)
    refused_now = v.status == "refused"
    if refused_now and qcfg.force:
        s.applied = s.T
        v.applied = "fitted"
        v.evidence["forced"] = True
        forced = Reason("forced", "forced: the output is written although the verdict is refused (--force)")
        v.warnings.append(forced)
        reporter.warning(forced)
    elif v.already_aligned:
        from ..geo.transforms import ShiftTransform

        s.applied = ShiftTransform(np.zeros(2))
        reporter.info(v.reasons[0])
    else:
        s.applied = None if refused_now else s.T
    fit_rep = {**s.fit_rep, "applied": v.applied}
    s.report = build_report(s, s.applied, s.final, len(s.kept), fit_rep, s.accuracy, s.tile_rows)
    # a --force output says so at the top of its report (and in its raster's tags, report.result_tags)
    s.report["forced"] = bool(refused_now and qcfg.force)
    s.timer.lap("verdict")


def refuse_unfitted(s: RunState, exc: TooFewGCPsError) -> None:
    """A run refused before any fit (no match, too few GCPs): ``verdict``, ``tile_rows`` and
    ``report`` with the evidence so far (tile map rows, GCP counts)."""
    from ..geo.gcps import GCPSet

    reason = exc.args[0] if exc.args and isinstance(exc.args[0], Reason) else Reason(
        "too_few_gcps_for_transform", str(exc), transform=s.fit_cfg.transform)
    n_independent = len(s.kept) if s.stages else 0
    s.T, s.final = None, GCPSet.empty()
    s.tile_rows = tile_rows(s, s.final)
    s.verdict = refused(reason, s.warnings, {**suggestion_context(s), "tiles": s.tile_rows},
                        {"gcps": {"n_raw": s.n_raw, "n_independent": n_independent}})
    s.report = build_report(s, None, s.final, n_independent, {}, {}, s.tile_rows)
    s.report["forced"] = False  # nothing was fitted: there is nothing --force could write


def refusal_error(s: RunState) -> TooFewGCPsError | RefusedError:
    """The exception of a refused run, carrying its :class:`~ufm_coreg.engine.result.CoregResult` as
    ``.result``: TooFewGCPsError when nothing was fitted or the GCPs were too few, else RefusedError."""
    reasons = s.verdict.reasons
    few = s.T is None or (bool(reasons) and getattr(reasons[0], "code", None) == FEW_GCPS_CODE)
    exc = (TooFewGCPsError if few else RefusedError)(refusal_message(s.verdict))
    exc.result = CoregResult("refused", s.T, s.final, s.report, s.written)
    return exc


def _spread_pick(tasks_with_counts, k: int):
    from ..geo.tiling import farthest_point_order

    if len(tasks_with_counts) <= k:
        return [t for t, _ in tasks_with_counts]
    centres = np.array([t.tile.centre for t, _ in tasks_with_counts], float)
    idx = farthest_point_order(centres, k)
    return [tasks_with_counts[i][0] for i in idx]


def content_window(s: RunState) -> int:
    """The content check's window side in work pixels for this run's grid
    (:func:`~ufm_coreg.geo.similarity.content_window_px`: the same ground whatever the work grid)."""
    from ..geo.similarity import content_window_px

    info = s.grid_info or {}
    native = [float(info[k]) for k in ("moving_res_in_ref", "reference_res") if info.get(k)]
    return content_window_px(getattr(s.grid, "res", None), max(native) if native else None)


def similarity_samples(tasks: Sequence, gcps, T, grid, modalities, n_tiles: int = 4, kind: str = "auto",
                       search: bool = True, window_px: int | None = None) -> list:
    """Image similarity before/after ``T`` on up to ``n_tiles`` matched tiles (those holding final
    GCPs, spread over the overlap), each read with a margin that covers the correction; with
    ``search``, also the content check's windows (:func:`~ufm_coreg.geo.similarity.window_peaks`:
    where the similarity peaks around the warp, within :func:`peak_search_px`, on windows of about
    ``window_px``² work px; None: :data:`~ufm_coreg.geo.similarity.CONTENT_WINDOW_PX`)."""
    if n_tiles <= 0 or kind == "none" or not len(gcps):
        return []
    counts = {int(t): int(c) for t, c in zip(*np.unique(gcps.tile_id, return_counts=True))}
    cands = [(task, counts[task.tile.id]) for task in tasks if counts.get(task.tile.id)]
    out = []
    for task in _spread_pick(cands, n_tiles):
        s = _tile_similarity(task, T, grid, modalities, kind, search, window_px)
        if s is not None:
            s["tile_id"] = int(task.tile.id)
            out.append(s)
    return out


def _tile_similarity(task, T, grid, modalities, kind, search, window_px=None):
    """:func:`~ufm_coreg.geo.quality.similarity_change` of one tile read with a margin, or None."""
    from ..execute.tasks import read_tile_pair
    from ..geo.quality import similarity_change
    from ..geo.similarity import CONTENT_WINDOW_PX
    from ..geo.tiling import Tile

    t = task.tile
    corners = np.array([[t.col, t.row], [t.col + t.width - 1, t.row], [t.col, t.row + t.height - 1],
                        [t.col + t.width - 1, t.row + t.height - 1], list(t.centre)], float)
    corr = float(np.abs(T(corners) - corners).max())
    search_px = peak_search_px(corr) if search else 0
    m = int(math.ceil(corr)) + 3 + search_px
    c0, r0 = max(0, t.col - m), max(0, t.row - m)
    c1, r1 = min(grid.width, t.col + t.width + m), min(grid.height, t.row + t.height + m)
    big = Tile(t.id, c0, r0, c1 - c0, r1 - r0)
    try:
        # in the work grid's own frame (the fitted T includes any coarse offset the task carried;
        # a mask window is in that frame too, whatever the task's offset)
        mov, mv, ref, rv = read_tile_pair(replace(task, tile=big, moving_offset=(0, 0), moving_warp=None))
    except Exception as exc:  # a failed read only costs this piece of evidence
        log.warning("similarity check: tile %d could not be read (%s)", t.id, exc)
        return None
    dr, dc = t.row - r0, t.col - c0
    ref_c = ref[dr: dr + t.height, dc: dc + t.width]
    rv_c = rv[dr: dr + t.height, dc: dc + t.width]
    return similarity_change(mov, mv, (c0, r0), ref_c, rv_c, (t.col, t.row), T, modalities, kind, search_px,
                             window_px=window_px or CONTENT_WINDOW_PX)


def peak_search_px(correction_px: float, lo: int = 8, hi: int = 48) -> int:
    """Radius of the similarity-peak search around the warp: the largest correction in the tile plus
    4 px, so that the unwarped position is always a candidate, within ``lo``-``hi`` px."""
    return int(min(hi, max(lo, math.ceil(correction_px) + 4)))


def judge(gcps, T, quality_cfg, coverage, modalities, n_raw, dedup, similarity, warnings, context,
          inlier_ratio=None, tile_gcps=None):
    """The :class:`~ufm_coreg.geo.quality.Verdict` of a fitted run, with ``suggestions`` when it is
    not a plain ``aligned``. ``coverage``: the run's :class:`~ufm_coreg.geo.tiling.Coverage`."""
    from ..geo.quality import assess, suggest

    v = assess(gcps, T, quality_cfg, valid=coverage.valid, factor=coverage.factor, modalities=modalities,
               n_raw=n_raw, dedup=dedup, similarity=similarity, prior_warnings=warnings,
               inlier_ratio=inlier_ratio, tile_gcps=tile_gcps,
               expected_rotation_deg=float((context or {}).get("rotation_deg") or 0.0))
    if v.status != "aligned":
        v.suggestions = suggest(v, context)
    return v


def refused(reason: str, warnings, context, evidence=None):
    """A refused :class:`~ufm_coreg.geo.quality.Verdict` for a run that could not be fitted."""
    from ..geo.quality import refused_verdict, suggest

    v = refused_verdict(reason, evidence, warnings)
    v.suggestions = suggest(v, context)
    return v


def refusal_message(verdict) -> str:
    """One line: ``refused: <reasons>; next: <first suggestion>``."""
    msg = "refused: " + "; ".join(verdict.reasons or ["the evidence does not support a correction"])
    if verdict.suggestions:
        msg += "; next: " + verdict.suggestions[0]
    return msg
