"""Stage 13: the outputs, all or nothing.

:func:`write_outputs` writes the aligned raster (GDAL's warper onto the reference grid, or the
moving pixels with a corrected geotransform), the GCP exports, the tile map and the report into
temporary files and renames them at the very end (:class:`~ufm_coreg.geo.warp.AtomicOutputs`): an
error or an interruption leaves no partial file, and OS/GDAL write failures become one-line
:class:`~ufm_coreg.errors.OutputError` (:class:`write_errors`). A refused run writes only its
evidence (:func:`write_evidence`). Inputs are never modified (:func:`check_inputs_untouched`).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from ..progress import Stage, check_cancelled
from .report import result_tags
from .state import RunState

log = logging.getLogger(__name__)

__all__ = ["write_outputs", "write_evidence", "write_exports", "gcp_fields", "tile_map_path", "stage_tile_map",
           "write_errors", "check_inputs_untouched", "RESULT_KINDS"]

#: the outputs a refused run does not write; with ``--overwrite`` a previous one at its path is removed
RESULT_KINDS = ("raster", "points", "gcps", "gcp_csv", "vrt")


def write_outputs(s: RunState) -> None:
    """Stage 13: every planned output of an accepted (or forced) run; ``written`` (kind -> path)."""
    from ..geo.report import write_json
    from ..geo.warp import AtomicOutputs

    targets, report, reporter = s.targets, s.report, s.reporter
    with AtomicOutputs() as outs, write_errors():
        if "raster" in targets:
            report["outputs"]["raster"] = _write_raster(s, outs)
            s.written["raster"] = str(targets["raster"])
        s.timer.lap("write")
        check_cancelled(reporter)
        reporter.progress(0.97, "writing exports and the report")
        write_exports(targets, outs, s.final, s.T, s.grid, s.mov, s.written, s.ref_grid, s.applied)
        for k in ("points", "gcps", "gcp_csv", "vrt"):
            if k in s.written:
                report["outputs"][k] = s.written[k]
        if "report" in targets or "tile_map" in targets:
            stage_tile_map(s.cfg, targets, outs, report, s.grid, s.tile_rows, s.verdict.evidence.get("tiles"),
                           s.verdict.status != "aligned", s.written)
        s.timer.lap("exports")
        report["timings"] = s.timer.done()
        if "report" in targets:
            s.written["report"] = str(targets["report"])
            report["outputs"]["report"] = s.written["report"]
            write_json(outs.temp_for(targets["report"]), report)
        check_cancelled(reporter)
        outs.commit()
    check_inputs_untouched(s.mov, s.ref)
    reporter.progress(1.0, "done")


def _write_raster(s: RunState, outs) -> dict:
    """The aligned raster into ``outs``; returns its summary for ``report["outputs"]["raster"]``."""
    from ..geo.warp import corrected_geotransform, write_aligned, write_no_resample

    o, target = s.cfg.output, s.targets["raster"]
    stage = Stage(s.reporter, 0.8, 0.97)
    tags = result_tags(s.report)
    if o.no_resample:
        corrected = corrected_geotransform(s.mov_grid, s.grid, s.applied)
        return write_no_resample(s.mov.path, corrected, target, outs, o.format, dict(o.creation_options),
                                 o.block_size, stage, tags=tags)
    return write_aligned(s.mov.path, s.ref_grid, s.grid, s.applied, target, outs, o.resampling, o.format,
                         dict(o.creation_options), o.block_size, stage, tags=tags)


def gcp_fields(T, gcps) -> dict:
    """Extra per-GCP export columns: ``sigma_px`` (a-posteriori positional σ per axis, work px,
    :func:`~ufm_coreg.geo.quality.gcp_sigma`) and ``weight`` (the fit weight confidence / σ²)."""
    from ..geo.quality import gcp_sigma

    sigma, _ = gcp_sigma(T, gcps)
    return {"sigma_px": sigma, "weight": gcps.weights()}


def _gcp_export_arrays(gcps, T, grid, mov_info):
    """Moving native pixel coords, reference map coords and residuals of ``gcps`` for the exports."""
    from ..geo.grid import map_to_pixel, transform_xy

    mov_map = transform_xy(grid.crs_wkt, mov_info.crs_wkt, grid.to_map(gcps.mov_xy))
    mov_pixel = map_to_pixel(mov_info.transform, mov_map)
    map_xy = grid.to_map(gcps.ref_xy)
    res = T(gcps.ref_xy) - gcps.mov_xy
    fields = {"confidence": gcps.confidence, "sigma2": gcps.sigma2, **gcp_fields(T, gcps), "tile_id": gcps.tile_id,
              "residual_px": np.hypot(res[:, 0], res[:, 1])}
    return mov_pixel, map_xy, res, fields


def write_exports(targets, outs, gcps, T, grid, mov_info, written: dict, out_grid=None, applied=None) -> None:
    """The GCP exports asked for (``points``, ``gcps``, ``gcp_csv``, ``vrt``) into ``outs``."""
    if not any(k in targets for k in ("points", "gcps", "gcp_csv", "vrt")):
        return
    from ..geo import exports

    mov_pixel, map_xy, res, fields = _gcp_export_arrays(gcps, T, grid, mov_info)
    crs_wkt = grid.crs_wkt
    if "points" in targets:
        # sourceX/Y in the moving raster's own (current) map coordinates: QGIS >= 3.24 with a georeferenced raster
        exports.write_points(outs.temp_for(targets["points"]), mov_pixel, map_xy, crs_wkt=crs_wkt, residuals=res,
                             fields=fields, source_transform=mov_info.transform)
        written["points"] = str(targets["points"])
    if "gcps" in targets:
        exports.write_gcp_vector(outs.temp_for(targets["gcps"]), mov_pixel, map_xy, crs_wkt=crs_wkt, residuals=res,
                                 fields=fields)
        written["gcps"] = str(targets["gcps"])
    if "gcp_csv" in targets:
        exports.write_gcp_csv(outs.temp_for(targets["gcp_csv"]), mov_pixel, map_xy, crs_wkt=crs_wkt, residuals=res,
                              fields=fields)
        written["gcp_csv"] = str(targets["gcp_csv"])
    if "vrt" in targets:
        # GCPs sampled from the transform the raster is written with, so that gdalwarp's own fit on
        # them is that transform (geo.warp.gdal_model): gdalwarp on this VRT redoes the warp
        from ..geo.grid import GridSpec
        from ..geo.warp import gdal_model

        tmp = outs.temp_for(targets["vrt"])
        mov_grid = GridSpec(mov_info.crs_wkt, tuple(mov_info.transform)[:6], mov_info.width, mov_info.height)
        model = gdal_model(out_grid or grid, grid, applied if applied is not None else T, mov_grid)
        exports.write_gcp_vrt(tmp, mov_info.path, model.pixel_line - 0.5, model.xy, crs_wkt=model.crs_wkt)
        written["vrt"] = str(targets["vrt"])


def tile_map_path(output_cfg, report_path):
    """Where the tile map goes: the configured path, or REPORT stem + ``.tiles.geojson`` for
    ``"auto"`` (None when there is no report or the map is switched off)."""
    tm = output_cfg.tile_map
    if tm is None:
        return None
    if tm != "auto":
        return Path(tm)
    if report_path is None:
        return None
    name = Path(report_path).name
    stem = name[: -len(".report.json")] if name.endswith(".report.json") else Path(name).stem
    return Path(report_path).with_name(stem + ".tiles.geojson")


def stage_tile_map(cfg, targets, outs, report, grid, rows, agreement, wanted: bool, written: dict) -> None:
    """Write the per-tile GeoJSON map into ``outs``: to an explicit ``tile_map`` path always, next to
    the report (``tile_map="auto"``) when ``wanted`` (the verdict is not a plain ``aligned``)."""
    from ..errors import UfmError
    from ..geo.quality import write_tile_map
    from ..geo.warp import check_output_path

    if "tile_map" in targets:
        target = targets["tile_map"]
    elif wanted and "report" in targets:
        target = tile_map_path(cfg.output, targets["report"])
        if target is None:
            return
        try:
            target = check_output_path(target, [], cfg.output.overwrite, "tile map")
        except UfmError as exc:
            log.warning("tile map not written: %s", exc)
            return
    else:
        # a plain "aligned" run writes no automatic tile map: one a previous run left next to the
        # report it replaces (--overwrite) goes with that report
        old = tile_map_path(cfg.output, targets["report"]) if "report" in targets else None
        if old is not None and cfg.output.overwrite and Path(old).exists():
            outs.remove_on_commit(old)
        return
    write_tile_map(outs.temp_for(target), grid, rows, agreement)
    written["tile_map"] = str(target)
    report["outputs"]["tile_map"] = str(target)


def write_evidence(s: RunState) -> None:
    """A refused run writes no raster and no GCP export: only a report the user asked for by name
    (``--report PATH``) and the tile map next to it (or at ``--tile-map``); ``written``.

    A previous result at this run's paths (possible only with ``--overwrite``) does not stay to claim
    success: its raster and GCP exports are removed, and its report (at the automatic path too) is
    replaced by this run's refused one, with the tile map next to it. ``report["superseded"]``
    lists the files removed."""
    from ..geo.report import write_json
    from ..geo.warp import AtomicOutputs

    cfg, targets, report, written = s.cfg, s.targets, s.report, s.written
    explicit = cfg.output.report not in (None, "auto")
    stale = [Path(targets[k]) for k in RESULT_KINDS if k in targets and Path(targets[k]).exists()]
    replace_report = "report" in targets and (explicit or Path(targets["report"]).exists())
    keep = {k: v for k, v in targets.items() if (k == "report" and replace_report) or k == "tile_map"}
    report["superseded"] = [str(p) for p in stale]
    if not keep and not stale:
        return
    with AtomicOutputs() as outs, write_errors():
        for p in stale:  # removed once the refused report is in place
            outs.remove_on_commit(p)
        if keep:
            stage_tile_map(cfg, keep, outs, report, s.grid, s.tile_rows, s.verdict.evidence.get("tiles"), True,
                           written)
        report["timings"] = s.timer.done()
        if "report" in keep:
            written["report"] = str(keep["report"])
            report["outputs"]["report"] = written["report"]
            write_json(outs.temp_for(keep["report"]), report)
        outs.commit()
    if stale:
        log.warning("removed the previous result (%s): this run was refused%s", ", ".join(p.name for p in stale),
                    f"; its report is {written['report']}" if "report" in written else "")


class write_errors:
    """Turn OS/GDAL write failures (disk full, permissions) into one-line OutputErrors."""

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        from rasterio.errors import RasterioError

        from ..errors import OutputError, UfmError

        if exc_type is not None and issubclass(exc_type, (OSError, RasterioError)) and not issubclass(exc_type, UfmError):
            raise OutputError(
                f"could not write the outputs ({str(exc).splitlines()[0] if str(exc) else exc_type.__name__}); "
                "check the free disk space and the permissions of the output folder"
            ) from exc
        return False


def check_inputs_untouched(*infos) -> None:
    """Log an error for an input whose modification time changed during the run."""
    for info in infos:
        try:
            if os.stat(info.path).st_mtime != info.mtime:
                log.error("input %s changed during the run (another program wrote to it?)", info.path)
        except OSError:
            pass
