"""The engine's two runs: :func:`coregister` (the stages in order) and :func:`apply_solution`."""
from __future__ import annotations

from ..errors import InputError, TooFewGCPsError
from ..progress import NullReporter, check_cancelled
from . import fit, gcps, masks, match, plan, verdict, write
from .result import CoregResult
from .state import RunState, Timer, make_config

__all__ = ["coregister", "apply_solution"]


def coregister(moving, reference, output=None, config=None, progress=None, executor=None, **overrides) -> CoregResult:
    """Co-register ``moving`` onto ``reference``; write the aligned raster to ``output`` if given.

    moving, reference: paths of rasters GDAL reads (GeoTIFF, COG, JPEG 2000, VRT, ...).
    output: path of the aligned raster (on the reference grid), or None to only compute the solution.
    config: a :class:`~ufm_coreg.config.CoregConfig` or a dict (nested or flat keys); ``overrides``
    are flat keys on top (``tile_size=256, matcher="classical"``).
    progress: a :class:`~ufm_coreg.progress.Reporter` (default: silent, never cancelled).
    executor: an :class:`~ufm_coreg.execute.base.Executor` (default: in-process, or a local pool when
    ``workers > 1``); one passed in is not closed here.

    Raises :class:`~ufm_coreg.errors.InputError`/``NoOverlapError``/``OutputError``/``ConfigError``
    (bad input, exit code 2), :class:`~ufm_coreg.errors.TooFewGCPsError` or ``RefusedError``
    (refused, exit code 1, the result as ``.result``), :class:`~ufm_coreg.errors.CancelledError`
    (exit code 130). Nothing is written unless it succeeds.
    """
    import tempfile

    from rasterio.errors import RasterioIOError

    from ..execute.tasks import close_cached_readers
    from ..geo.raster import gdal_env, unreadable_input

    cfg = make_config(config, overrides)
    reporter = progress or NullReporter()
    timer = Timer()
    # scratch: the work-grid mask rasters (ufm_coreg.geo.masks), removed when the run ends
    with gdal_env(cfg.input.gdal_cache_mb), tempfile.TemporaryDirectory(prefix="ufm-coreg-") as scratch:
        state = RunState(cfg, reporter, timer, moving, reference, output, executor, scratch)
        try:
            return run_stages(state)
        except RasterioIOError as exc:  # a block of an input GDAL cannot read: bad input, named
            bad = unreadable_input(exc, {"moving": moving, "reference": reference})
            if bad is None:
                raise
            raise bad from exc
        finally:
            close_cached_readers()  # the rasters this process opened for reading windows


def run_stages(s: RunState) -> CoregResult:
    """The stages of one run, in order; each reads and fills in the run state."""
    plan.open_inputs(s)       # 1. rasters, bands, output paths
    plan.plan_tiles(s)        # 2. work grid over the overlap, coverage, tiles
    plan.choose_matcher(s)    # 3. modality of each side, the matcher and its options
    masks.prepare_masks(s)    # 4. mask files, QA bands, cloud screen on the work grid
    match.search_offset(s)    # 5. rotation / coarse search: one displacement for the whole overlap
    match.match_tiles(s)      # 6. tile tasks through the executor
    match.search_pairs(s)     # 7. pair-level search of tiles that found too little or disagree with neighbours
    gcps.collect_gcps(s)      # 8. matches -> GCPs on the work grid
    try:
        gcps.filter_gcps(s)   # 9. masks, staged filters, de-duplication, fit cap
        fit.fit_transform(s)  # 10. T: the kind asked for, or the cross-validated choice
    except TooFewGCPsError as exc:
        verdict.refuse_unfitted(s, exc)  # refused before any fit: the evidence still goes to a report
        write.write_evidence(s)
        raise verdict.refusal_error(s) from exc
    fit.reject_outliers(s)    # 11. model-based rejection, refit, accuracy
    verdict.decide(s)         # 12. the verdict and what the output is written with
    if s.refused:
        write.write_evidence(s)
        raise verdict.refusal_error(s)
    write.write_outputs(s)    # 13. raster, exports, tile map, report: atomically
    return CoregResult(s.verdict.status, s.T, s.final, s.report, s.written, applied_transform=s.applied)


def apply_solution(solution, moving, output, config=None, progress=None, **overrides) -> CoregResult:
    """Re-apply a saved solution (a report path or dict) to ``moving`` and write ``output``.

    ``moving`` must be on the grid of the solution's moving raster (same CRS, geotransform and size:
    another band or file of the same acquisition). Output options (``resampling``, ``format``,
    ``creation_options``, ``no_resample``, ``overwrite``, ``block_size``) come from ``config``/
    ``overrides``; the output grid is the solution's (the reference grid).
    """
    from ..geo.gcps import GCPSet
    from ..geo.grid import GridSpec
    from ..geo.raster import gdal_env, open_raster
    from ..geo.report import load_solution
    from ..geo.warp import AtomicOutputs, check_output_path, corrected_geotransform, write_aligned, write_no_resample

    cfg = make_config(config, overrides)
    reporter = progress or NullReporter()
    timer = Timer()
    sol = load_solution(solution)
    with gdal_env(cfg.input.gdal_cache_mb):
        mov = open_raster(moving, "moving")
        grid = GridSpec.of_raster(mov)
        if not grid.same_as(sol.moving_grid):
            raise InputError(
                f"{mov.path} is not on the grid of the solution's moving raster ({mov.width}×{mov.height} vs "
                f"{sol.moving_grid.width}×{sol.moving_grid.height}, or another CRS/geotransform); apply a solution "
                "only to bands or files of the same acquisition on the same grid"
            )
        target = check_output_path(output, [mov.path], cfg.output.overwrite, "output")
        T = sol.T()
        o = cfg.output
        timer.lap("open")
        with AtomicOutputs() as outs, write.write_errors():
            if o.no_resample:
                corrected = corrected_geotransform(grid, sol.work_grid, T)
                summary = write_no_resample(mov.path, corrected, target, outs, o.format, dict(o.creation_options),
                                            o.block_size, reporter)
            else:
                summary = write_aligned(mov.path, sol.output_grid, sol.work_grid, T, target, outs, o.resampling,
                                        o.format, dict(o.creation_options), o.block_size, reporter)
            check_cancelled(reporter)
            outs.commit()
        timer.lap("write")
    report = {"status": "aligned", "solution": sol.to_dict(), "outputs": {"raster": summary},
              "timings": timer.done(), "verdict": {"status": "aligned", "warnings": []}}
    reporter.progress(1.0, "done")
    return CoregResult("aligned", T, GCPSet.empty(), report, {"raster": str(target)})
