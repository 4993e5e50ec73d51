"""The engine's one entry point: ``coregister`` (and ``apply_solution`` to re-apply a saved solution).

Front ends (CLI, QGIS, notebooks) translate their arguments into a :class:`~ufm_coreg.config.CoregConfig`
and call one function here. Data flow (DESIGN.md): open + validate both rasters -> work grid over the
overlap -> tiles (coarse validity check, even cap) -> executor runs tile tasks in batches (progress
and cancellation between batches) -> GCPs on the work grid -> staged filtering -> transform fit
(cross-validated choice for ``auto``) -> final model-based rejection -> aligned raster written window
by window + exports + JSON report, all atomically (temporary files renamed at the very end; on any
error or interruption no partial output remains). Inputs are never modified.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, CoregistrationError, InputError, NoOverlapError, TooFewGCPsError
from .progress import NullReporter, Stage, check_cancelled

log = logging.getLogger(__name__)
#: ``extra`` of a log record whose message also went to the Reporter: a front end that shows the
#: Reporter's messages drops these records (ufm_coreg.cli.options.setup_logging), so each warning
#: reaches the user once; Python callers without a Reporter get them through logging
REPORTED = {"ufm_reported": True}

__all__ = ["coregister", "apply_solution", "CoregResult", "resolve_matcher", "resolve_modality", "SUMMARY_PROTOCOL"]

#: version of the ``--json`` summary's layout (:meth:`CoregResult.summary`); front ends that read it
#: (the QGIS plugin) check it. Raised when a key they read changes meaning or disappears.
SUMMARY_PROTOCOL = 1


@dataclass
class CoregResult:
    """What a run returns.

    status: the verdict, ``"aligned"``, ``"aligned-with-warnings"`` or ``"refused"`` (a refused run
    raises :class:`~ufm_coreg.errors.RefusedError` or ``TooFewGCPsError`` carrying this result as
    ``.result``, unless forced); transform: the fitted ``T`` (reference work px -> moving work px;
    None when nothing could be fitted); applied_transform: the ``T`` the output was written with
    (the identity when the verdict says "already aligned"; None when nothing was applied);
    gcps: the GCPs kept after every filter (work-grid pixels); report: the report dict (also written
    as JSON when a report path applies; ``report["verdict"]`` = ``{"status", "reasons", "warnings",
    "already_aligned", "applied", "suggestions", "evidence"}``); outputs: kind -> path of every file
    written (``raster``, ``report``, ``points``, ``gcps``, ``gcp_csv``, ``vrt``, ``tile_map``).
    """

    status: str
    transform: Any
    gcps: Any
    report: dict
    outputs: dict = field(default_factory=dict)
    applied_transform: Any = None

    @property
    def verdict(self) -> dict:
        return self.report.get("verdict") or {}

    @property
    def output(self) -> str | None:
        return self.outputs.get("raster")

    @property
    def report_path(self) -> str | None:
        return self.outputs.get("report")

    @property
    def accuracy(self) -> dict:
        """``report["accuracy"]``: ``rmse_px``, ``rmse_map``, ``ce90_px``, ``max_px``, ``n_gcps``,
        ``mean_shift_px`` (the fitted ``T(p) - p`` averaged over the overlap), ``map_units_per_px``
        ({} when nothing was fitted)."""
        return self.report.get("accuracy") or {}

    @property
    def residuals(self):
        """(N, 2) residuals ``T(ref_xy) - mov_xy`` of the GCPs the fit kept, work-grid pixels (x =
        column, y = row); an empty array when nothing was fitted."""
        if self.transform is None or self.gcps is None or not len(self.gcps):
            return np.zeros((0, 2))
        return self.transform(self.gcps.ref_xy) - self.gcps.mov_xy

    def correction(self) -> dict | None:
        """The mean displacement the output gave the moving image's content, east and north
        positive: ``{"east_px", "north_px", "east_map", "north_map"}`` (work-grid pixels and map
        units), None when no fitted correction was applied (refused, "already aligned")."""
        shift = self.accuracy.get("mean_shift_px")
        grid = self.report.get("work_grid") or {}
        if self.verdict.get("applied") != "fitted" or shift is None or "transform" not in grid:
            return None
        a, b, _, d, e, _ = grid["transform"][:6]
        dc, dr = -float(shift[0]), -float(shift[1])  # T(p) - p is where the content was; it moves back
        east, north = a * dc + b * dr, d * dc + e * dr
        res = float(grid.get("res") or np.hypot(a, d))
        return {"east_px": east / res, "north_px": north / res, "east_map": east, "north_map": north}

    def summary(self) -> dict:
        """The ``--json`` summary: status, output, report, transform, n_gcps, rmse_px, shift_px, verdict,
        applied (``fitted`` | ``identity`` | ``none``: what the output received; ``transform`` and
        ``shift_px`` describe the fit), moving and reference (the input paths: the moving one is the
        raster that was changed), correction (:meth:`correction`); protocol (:data:`SUMMARY_PROTOCOL`,
        the version of this object's layout) and outputs (kind -> path of every file written: ``raster``,
        ``report``, ``tile_map``, ``points``, ``gcps``, ``gcp_csv``, ``vrt``)."""
        acc = self.accuracy
        inputs = self.report.get("inputs") or {}
        return {
            "protocol": SUMMARY_PROTOCOL,
            "outputs": dict(self.outputs),
            "status": self.status,
            "output": self.output,
            "report": self.report_path,
            "transform": self.report.get("fit", {}).get("chosen"),
            "n_gcps": int(len(self.gcps)) if self.gcps is not None else 0,
            "rmse_px": acc.get("rmse_px"),
            "shift_px": acc.get("mean_shift_px"),
            "verdict": self.report.get("verdict"),
            "applied": (self.report.get("verdict") or {}).get("applied"),
            "moving": (inputs.get("moving") or {}).get("path"),
            "reference": (inputs.get("reference") or {}).get("path"),
            "correction": self.correction(),
        }


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


class _Timer:
    def __init__(self):
        self.t = {}
        self._start = time.perf_counter()
        self._last = self._start

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.t[name] = round(self.t.get(name, 0.0) + now - self._last, 4)
        self._last = now

    def done(self) -> dict:
        out = dict(self.t)
        out["total"] = round(time.perf_counter() - self._start, 4)
        return out


def _make_config(config, overrides):
    from .config import CoregConfig

    if config is None:
        cfg = CoregConfig()
    elif isinstance(config, CoregConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = CoregConfig.from_dict(config)
    else:
        raise ConfigError(f"config must be a CoregConfig or a dict, got {type(config).__name__}")
    return cfg.replace(overrides) if overrides else cfg


def resolve_matcher(matching, modalities: tuple[str, str] | None = None) -> tuple[str, str]:
    """``(name, reason)`` of the matcher to run for a :class:`~ufm_coreg.config.MatchingConfig`;
    ``auto`` depends on the (moving, reference) modalities and on the shipped weights
    (:func:`ufm_coreg.matching.registry.resolve_auto_matcher`)."""
    name = matching.matcher
    if name != "auto":
        return name, "chosen by the user"
    try:
        from .matching.registry import resolve_auto_matcher
    except ImportError:
        return "classical", "matcher registry not installed; the classical matcher is the built-in default"
    return resolve_auto_matcher(modalities)


def resolve_modality(requested: str, info, bands, sample) -> tuple[str, str, str]:
    """``(modality, source, reason)``: the user's choice or a guess from the data and names."""
    from .modalities import get_modality, guess_modality

    if requested and requested != "auto":
        return get_modality(requested).name, "given", "set by the user"
    desc = info.descriptions[bands.bands[0] - 1] if len(bands.bands) == 1 else None
    mod, reason = guess_modality(sample, name=Path(info.path).name, band_description=desc)
    return mod, "guessed", reason


def _plan_outputs(cfg, output, inputs: list[str]) -> dict:
    """kind -> validated Path for every output of this run."""
    from .geo.warp import check_output_path

    o = cfg.output
    targets: dict[str, Path] = {}
    if output is not None:
        targets["raster"] = check_output_path(output, inputs, o.overwrite, "output")
    def auto(value, suffix):
        # "auto": next to the output raster (OUTPUT stem + suffix); no output raster -> not written
        if value != "auto":
            return value
        return None if output is None else str(Path(output).with_suffix("")) + suffix

    report = auto(o.report, ".report.json")
    points = auto(o.points, ".points")
    gcps = auto(o.gcps, ".gcps.gpkg")
    tile_map = o.tile_map if o.tile_map not in (None, "auto") else None
    for kind, value in (("report", report), ("points", points), ("gcps", gcps), ("gcp_csv", o.gcp_csv),
                        ("vrt", o.vrt), ("tile_map", tile_map)):
        if value:
            targets[kind] = check_output_path(value, inputs, o.overwrite, f"{kind} output")
    if "gcps" in targets and targets["gcps"].suffix.lower() not in (".gpkg", ".geojson", ".json"):
        raise ConfigError(f"--gcps must end in .gpkg or .geojson, got {targets['gcps'].name}")
    seen = {}
    for kind, p in targets.items():
        if p in seen:
            raise ConfigError(f"the {kind} and {seen[p]} outputs are the same file {p}; give different paths")
        seen[p] = kind
    return targets


def _reject(T, gcps, k):
    """Adapter over :func:`ufm_coreg.geo.filtering.reject_by_model` (GCPSet or (set, info) or a mask)."""
    from .geo.filtering import reject_by_model

    out = reject_by_model(T, gcps, k)
    info = {}
    if isinstance(out, tuple):
        out, info = out[0], (out[1] if len(out) > 1 else {})
    if isinstance(out, np.ndarray) and out.dtype == bool:
        out = gcps.subset(out)
    return out, (info if isinstance(info, dict) else {"info": info})


def _cap_gcps(gcps, max_points: int, grid) -> tuple[Any, dict | None]:
    """At most ``max_points`` GCPs: the best (``confidence / sigma2``) per cell of a grid whose cell
    grows until few enough cells are occupied, so the subset stays spread over the overlap."""
    from .geo.filtering import best_per_cell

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


def _small_scene_filter(filter_cfg, grid):
    """The GCP filter of a scene smaller than 8 thinning cells a side: thinned at an eighth of its
    smaller side (at least the pair search's template step), so that a 120-px patch keeps enough
    GCPs for more than a shift; larger scenes keep ``thin_cell_px``."""
    from dataclasses import replace as dc_replace

    from .matching.pair_search import DENSE_STEP

    cell = filter_cfg.thin_cell_px
    small = max(float(DENSE_STEP), min(grid.width, grid.height) / 8.0)
    return dc_replace(filter_cfg, thin_cell_px=small) if 0 < small < cell else filter_cfg


def _fit(gcps, fit_cfg, warnings: list, support_px: float = 0.0) -> tuple[Any, dict]:
    """Fit ``T`` on the kept GCPs; returns ``(T, fit report)``. ``support_px``: the matcher's patch or
    template side, the least spatial-CV buffer (matches closer than it share pixels)."""
    from .geo.transforms import MIN_POINTS, fit_transform, select_transform

    w = gcps.weights()
    kind = fit_cfg.transform
    n = len(gcps)
    try:
        if n < fit_cfg.min_gcps:
            raise TooFewGCPsError(
                f"only {n} good GCPs survived filtering, fewer than the {fit_cfg.min_gcps} required; "
                "the images may not overlap in content or differ too much: try more tiles (--max-tiles), "
                "a lower --min-valid, another --matcher, or --fallback shift"
            )
        if kind == "auto":
            T, rep = select_transform(gcps.ref_xy, gcps.mov_xy, w, candidates=fit_cfg.candidates,
                                      min_buffer_px=support_px)
            rep = dict(rep)
            rep["cv"] = {**rep.get("cv", {}), "matcher_support_px": support_px or None}
            T, rep = _confirm_by_regions(T, rep, gcps, w, fit_cfg.candidates, support_px)
        else:
            T = fit_transform(kind, gcps.ref_xy, gcps.mov_xy, w)
            rep = {"chosen": kind, "reason": "set by the user", "cv_rmse_px": {}, "n_points": n}
        rep["fallback_used"] = False
        return T, rep
    except TooFewGCPsError as exc:
        if fit_cfg.fallback != "shift" or n < MIN_POINTS["shift"]:
            raise
        T = fit_transform("shift", gcps.ref_xy, gcps.mov_xy, w)
        msg = f"fallback to a shift: {exc}"
        warnings.append(msg)
        return T, {"chosen": "shift", "reason": msg, "cv_rmse_px": {}, "n_points": n, "fallback_used": True}


def _confirm_by_regions(T, rep, gcps, w, candidates, support_px):
    """Keep a TPS or poly3 that ``--transform auto`` chose only when GCPs in *other* parts of the scene
    confirm it (:func:`ufm_coreg.geo.filtering.region_holdout`: each quarter of the GCPs predicted from
    the rest): its region-held-out RMSE must be at least ``REL_GAIN`` lower than that of the best
    simpler candidate; otherwise the choice is made again without it (``rep["region_check"]``). On a
    scene too small for the neighbourhood CV to leave out the matcher's support (``support_px``
    above the capped CV buffer) an affine and a poly2 need the same confirmation."""
    from .geo.filtering import REGION_KINDS, region_holdout
    from .geo.spatial_cv import cv_buffer_px
    from .geo.transforms import KINDS, REL_GAIN, select_transform

    checks = []
    kinds = REGION_KINDS
    if support_px and cv_buffer_px(gcps.ref_xy, support_px) < support_px:
        # the scene is too small for the neighbourhood CV to leave out the matcher's support (its
        # buffer is capped at a fifth of the extent): every kind above a shift needs the regions
        kinds = tuple(k for k in KINDS if k != "shift")
    while T.kind in kinds:
        simpler = [k for k in KINDS[: KINDS.index(T.kind)] if k in candidates and rep["cv_rmse_px"].get(k) is not None]
        if not simpler:
            break
        buf = cv_buffer_px(gcps.ref_xy, support_px)
        rr = region_holdout([T.kind] + simpler, gcps.ref_xy, gcps.mov_xy, w, buf)
        base = [v for k, v in rr.items() if k != T.kind and v is not None]
        ok = rr.get(T.kind) is not None and base and rr[T.kind] <= min(base) * (1.0 - REL_GAIN)
        checks.append({"kind": T.kind, "region_rmse_px": rr, "confirmed": bool(ok), "buffer_px": buf})
        if ok:
            break
        old = T.kind
        cands = tuple(k for k in candidates if KINDS.index(k) < KINDS.index(old))
        T, new_rep = select_transform(gcps.ref_xy, gcps.mov_xy, w, candidates=cands, min_buffer_px=support_px)
        new_rep = dict(new_rep)
        new_rep["cv_rmse_px"] = {**rep["cv_rmse_px"], **new_rep["cv_rmse_px"]}
        new_rep["cv"] = {**new_rep.get("cv", {}), "matcher_support_px": support_px or None}
        new_rep["reason"] = (f"{old} was not confirmed by GCPs in other parts of the scene (region-held-out "
                             f"RMSE {rr[old] if rr.get(old) is not None else float('nan'):.3f} px against "
                             f"{min(base) if base else float('nan'):.3f} px); {new_rep['reason']}")
        rep = new_rep
    if checks:
        rep["region_check"] = checks
    return T, rep


def _displacement_stats(T, grid) -> dict:
    """Mean and max of ``T(p) - p`` over an 11×11 lattice of the work grid."""
    xs = np.linspace(0, grid.width - 1, 11)
    ys = np.linspace(0, grid.height - 1, 11)
    gx, gy = np.meshgrid(xs, ys)
    p = np.stack([gx.ravel(), gy.ravel()], 1)
    d = T(p) - p
    r = np.hypot(d[:, 0], d[:, 1])
    return {"mean_shift_px": d.mean(0).tolist(), "max_shift_px": float(r.max()),
            "mean_shift_map": (d.mean(0) * grid.res).tolist()}


def _accuracy(T, gcps, grid) -> dict:
    from .geo.transforms import ce90, residuals, rmse

    res = residuals(T, gcps) if len(gcps) else np.zeros((0, 2))
    radial = np.hypot(res[:, 0], res[:, 1]) if len(res) else np.zeros(0)
    out = {
        "n_gcps": int(len(gcps)),
        "rmse_px": rmse(res),
        "rmse_map": rmse(res) * grid.res,
        "ce90_px": ce90(res),
        "max_px": float(radial.max()) if len(radial) else None,
        "mean_residual_px": res.mean(0).tolist() if len(res) else None,
        "map_units_per_px": grid.res,
        "note": "residuals of the GCPs the fit used (T(ref_xy) - mov_xy), work-grid pixels",
    }
    out.update(_displacement_stats(T, grid))
    return out


def _gcp_export_arrays(gcps, T, grid, mov_info):
    """Moving native pixel coords, reference map coords and residuals of ``gcps`` for the exports."""
    from .geo.grid import map_to_pixel, transform_xy

    mov_map = transform_xy(grid.crs_wkt, mov_info.crs_wkt, grid.to_map(gcps.mov_xy))
    mov_pixel = map_to_pixel(mov_info.transform, mov_map)
    map_xy = grid.to_map(gcps.ref_xy)
    res = T(gcps.ref_xy) - gcps.mov_xy
    from .trust import gcp_fields

    fields = {"confidence": gcps.confidence, "sigma2": gcps.sigma2, **gcp_fields(T, gcps), "tile_id": gcps.tile_id,
              "residual_px": np.hypot(res[:, 0], res[:, 1])}
    return mov_pixel, map_xy, res, fields


def _write_exports(targets, outs, gcps, T, grid, mov_info, written: dict, out_grid=None, applied=None) -> None:
    if not any(k in targets for k in ("points", "gcps", "gcp_csv", "vrt")):
        return
    from .geo import exports

    mov_pixel, map_xy, res, fields = _gcp_export_arrays(gcps, T, grid, mov_info)
    crs_wkt = grid.crs_wkt
    if "points" in targets:
        tmp = outs.temp_for(targets["points"])
        # sourceX/Y in the moving raster's own (current) map coordinates: QGIS >= 3.24 with a georeferenced raster
        exports.write_points(tmp, mov_pixel, map_xy, crs_wkt=crs_wkt, residuals=res, fields=fields,
                             source_transform=mov_info.transform)
        written["points"] = str(targets["points"])
    if "gcps" in targets:
        tmp = outs.temp_for(targets["gcps"])
        exports.write_gcp_vector(tmp, mov_pixel, map_xy, crs_wkt=crs_wkt, residuals=res, fields=fields)
        written["gcps"] = str(targets["gcps"])
    if "gcp_csv" in targets:
        tmp = outs.temp_for(targets["gcp_csv"])
        exports.write_gcp_csv(tmp, mov_pixel, map_xy, crs_wkt=crs_wkt, residuals=res, fields=fields)
        written["gcp_csv"] = str(targets["gcp_csv"])
    if "vrt" in targets:
        tmp = outs.temp_for(targets["vrt"])
        # GCPs sampled from the transform the raster is written with, so that gdalwarp's own fit on
        # them is that transform (geo.warp.gdal_model): gdalwarp on this VRT redoes the warp
        from .geo.grid import GridSpec
        from .geo.warp import gdal_model

        mov_grid = GridSpec(mov_info.crs_wkt, tuple(mov_info.transform)[:6], mov_info.width, mov_info.height)
        model = gdal_model(out_grid or grid, grid, applied if applied is not None else T, mov_grid)
        exports.write_gcp_vrt(tmp, mov_info.path, model.pixel_line - 0.5, model.xy, crs_wkt=model.crs_wkt)
        written["vrt"] = str(targets["vrt"])


# --------------------------------------------------------------------------------------------------
# coregister
# --------------------------------------------------------------------------------------------------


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
    (bad input, exit code 2), :class:`~ufm_coreg.errors.TooFewGCPsError` (exit code 1),
    :class:`~ufm_coreg.errors.CancelledError` (exit code 130). Nothing is written unless it succeeds.
    """
    from rasterio.errors import RasterioIOError

    from .geo.raster import gdal_env

    cfg = _make_config(config, overrides)
    reporter = progress or NullReporter()
    timer = _Timer()
    from .execute.tasks import close_cached_readers

    import tempfile

    # scratch: the work-grid mask rasters (ufm_coreg.geo.masks), removed when the run ends
    with gdal_env(cfg.input.gdal_cache_mb), tempfile.TemporaryDirectory(prefix="ufm-coreg-") as scratch:
        try:
            return _coregister(moving, reference, output, cfg, reporter, executor, timer, scratch)
        except RasterioIOError as exc:  # a block of an input GDAL cannot read: bad input, named
            from .geo.raster import unreadable_input

            bad = unreadable_input(exc, {"moving": moving, "reference": reference})
            if bad is None:
                raise
            raise bad from exc
        finally:
            close_cached_readers()  # the rasters this process opened for reading windows


def _coregister(moving, reference, output, cfg, reporter, executor, timer, scratch=None) -> CoregResult:
    from .execute import make_executor
    from .execute.tasks import MatcherSpec, TileTask, read_tile_pair
    from .geo.filtering import filter_gcps
    from .geo.gcps import GCPSet
    from .geo.grid import GridSpec, plan_work_grid, same_crs
    from .geo.raster import open_raster, select_band_pair
    from .geo.report import REPORT_FORMAT, REPORT_VERSION, Solution, write_json
    from .geo.tiling import lay_tiles, read_coverage, select_tiles
    from .geo.warp import AtomicOutputs, corrected_geotransform, write_aligned, write_no_resample

    warnings: list[str] = []

    def warn(msg):
        warnings.append(msg)
        log.warning(msg, extra=REPORTED)
        reporter.warning(msg)

    # 1. inputs and outputs ---------------------------------------------------------------------
    reporter.progress(0.0, "opening the rasters")
    mov = open_raster(moving, "moving")
    ref = open_raster(reference, "reference")
    # the band of each side: the user's, the only one, or chosen by the band descriptions
    mov_bands, ref_bands = select_band_pair(mov, ref, cfg.input.moving_band, cfg.input.reference_band,
                                            cfg.input.moving_rgb, cfg.input.reference_rgb)
    reporter.info(f"matching moving {mov_bands.reason} onto reference {ref_bands.reason}")
    targets = _plan_outputs(cfg, output, [mov.path, ref.path])
    if cfg.output.no_resample:
        if not same_crs(mov.crs_wkt, ref.crs_wkt):
            raise ConfigError(
                "--no-resample needs the moving raster in the reference CRS; reproject it first or drop --no-resample"
            )
        if cfg.fit.transform not in ("shift", "affine") and cfg.fit.transform != "auto":
            raise ConfigError(
                f"--no-resample works only with --transform shift or affine, not {cfg.fit.transform}"
            )
    fit_cfg = cfg.fit
    if cfg.output.no_resample and fit_cfg.transform == "auto":
        # the corrected geotransform must be exact: only shift/affine are candidates
        from dataclasses import replace as dc_replace

        cands = tuple(c for c in fit_cfg.candidates if c in ("shift", "affine")) or ("shift", "affine")
        fit_cfg = dc_replace(fit_cfg, candidates=cands)
    timer.lap("open")

    # 2. work grid and tiles --------------------------------------------------------------------
    reporter.progress(0.01, "planning the work grid")
    mov_grid, ref_grid = GridSpec.of_raster(mov), GridSpec.of_raster(ref)
    grid, grid_info = plan_work_grid(mov_grid, ref_grid, cfg.input.work_resolution, mov.path, ref.path)
    tcfg = cfg.tiling
    tiles = lay_tiles(grid.width, grid.height, tcfg.tile_size, tcfg.tile_overlap)
    coverage = read_coverage(mov.path, mov_bands, ref.path, ref_bands, grid)
    if not coverage.valid.any():
        raise NoOverlapError(
            f"the overlap of {mov.name} and {ref.name} holds no pixel valid in both (moving valid "
            f"{coverage.moving_fraction:.0%}, reference valid {coverage.reference_fraction:.0%} of the overlap); "
            "check the nodata values and masks, or give rasters whose valid data overlap"
        )
    selected, statuses = select_tiles(tiles, coverage, tcfg.min_valid, tcfg.max_tiles)
    if not selected:
        best = max(f for _, f in statuses.values())
        raise NoOverlapError(
            f"no tile of {tcfg.tile_size} px has {tcfg.min_valid:.0%} valid data in both rasters (best {best:.0%}); "
            "lower --min-valid or --tile-size"
        )
    reporter.info(f"work grid {grid.width}×{grid.height} px at {grid.res:g}; {len(selected)} of {len(tiles)} tiles to match")
    timer.lap("plan")

    # 3. modalities and matcher -----------------------------------------------------------------
    centre = np.array([grid.width / 2.0, grid.height / 2.0])
    probe = min(selected, key=lambda t: float(np.hypot(*(np.array(t.centre) - centre))))
    probe_task = TileTask(probe, (mov.path, mov_bands.bands), (ref.path, ref_bands.bands), grid, ("optical", "optical"),
                          MatcherSpec("none"), tcfg.min_valid, "bilinear", cfg.input.gdal_cache_mb)
    m_img, m_valid, r_img, r_valid = read_tile_pair(probe_task)
    m_sample = m_img[m_valid] if m_img.ndim == 2 else m_img[m_valid].reshape(-1)
    r_sample = r_img[r_valid] if r_img.ndim == 2 else r_img[r_valid].reshape(-1)
    del m_img, r_img
    mod_m, src_m, why_m = resolve_modality(cfg.input.moving_modality, mov, mov_bands, m_sample)
    mod_r, src_r, why_r = resolve_modality(cfg.input.reference_modality, ref, ref_bands, r_sample)
    for side, src, why in (("moving", src_m, why_m), ("reference", src_r, why_r)):
        if src == "guessed":
            reporter.info(f"{side} modality guessed: {why}")
    mcfg = cfg.matching
    if isinstance(mcfg.matcher, str):
        mname, mreason = resolve_matcher(mcfg, (mod_m, mod_r))
        options = dict(mcfg.matcher_options)
        if mcfg.max_shift is not None:
            options.setdefault("max_shift", float(mcfg.max_shift))
        from .matching.registry import check_matcher_options, scene_tile_options

        check_matcher_options(mname, options)
        pair_options = dict(options)  # the pair-level search's: the matcher's own cascade
        options = scene_tile_options(mname, options, len(selected), tcfg.tile_size, fit_cfg.max_points)
        spec = MatcherSpec(mname, mcfg.weights, mcfg.device, tuple(sorted(options.items())))
        pair_spec = MatcherSpec(mname, mcfg.weights, mcfg.device, tuple(sorted(pair_options.items())))
    else:  # a matcher object given through the Python API
        mname, mreason = getattr(mcfg.matcher, "name", type(mcfg.matcher).__name__), "matcher object given"
        spec = pair_spec = MatcherSpec(mname, instance=mcfg.matcher)
    reporter.info(f"matcher: {mname} ({mreason})")
    timer.lap("prepare")

    # masks (mask files, QA bands, cloud screen) on the work grid; masked pixels never give GCPs
    from . import trust

    masks = trust.prepare_masks(cfg.masks, grid, {"moving": (mov.path, mov_bands.bands, mod_m),
                                                   "reference": (ref.path, ref_bands.bands, mod_r)}, scratch)
    min_valid_of = trust.task_min_valid(masks, selected, tcfg.min_valid)
    timer.lap("masks")

    # 3b. coarse search: one displacement for the whole overlap, when the tiles could not search it
    from .coarse import coarse_offset

    reporter.progress(0.02, "coarse search")
    check_cancelled(reporter)
    rotation, warp = None, None
    if mcfg.rotation_search:
        # asked for: the moving image matched rotated on the coarse grid first (ufm_coreg.rotation)
        from .rotation import search_rotation

        rotation = search_rotation((mov.path, mov_bands), (ref.path, ref_bands), grid, (mod_m, mod_r),
                                   mcfg.max_shift, mcfg.rotation_step, masks)
        reporter.info(f"rotation search ({rotation['seconds']:.1f} s): {rotation['reason']}")
        if rotation["applied"]:
            warp = tuple(tuple(row) for row in rotation["warp"])
        timer.lap("rotation")
    if warp is None:
        coarse = coarse_offset((mov.path, mov_bands), (ref.path, ref_bands), grid, (mod_m, mod_r), mcfg.max_shift,
                               mcfg.coarse_search, masks)
    else:  # the rotation search's warp holds the displacement too
        coarse = {"mode": mcfg.coarse_search, "applied": False, "offset": [0, 0],
                  "reason": "not run: the rotation search's warp includes the displacement"}
    offset = tuple(coarse["offset"])
    if coarse["applied"]:
        reporter.info(f"coarse search: {coarse['reason']}")
    timer.lap("coarse")

    # 4. match tiles through the executor ---------------------------------------------------------
    tasks = [TileTask(t, (mov.path, mov_bands.bands), (ref.path, ref_bands.bands), grid, (mod_m, mod_r), spec,
                      min_valid_of[t.id], "bilinear", cfg.input.gdal_cache_mb, trust.task_masks(masks, t, offset),
                      offset)
             for t in selected]
    if warp is not None:
        # read through the rotation found; a moving mask then applies to the GCPs only (trust.drop_masked)
        from dataclasses import replace as dc_replace

        tasks = [dc_replace(t, moving_warp=warp, masks=(None, t.masks[1])) for t in tasks]
    if executor is not None:
        try:  # a bare dask.distributed.Client becomes a DaskExecutor (ufm_coreg.execute.dask)
            from .execute.dask import coerce_executor
        except ImportError:  # pragma: no cover - the Dask executor module is optional
            coerce_executor = None
        if coerce_executor is not None:
            executor = coerce_executor(executor)
    own_executor = executor is None
    ex = make_executor(tcfg.workers, cfg.input.gdal_cache_mb) if own_executor else executor
    results = {}
    match_stage = Stage(reporter, 0.03, 0.75)
    try:
        from .execute.groups import flatten_results, plan_rounds

        # one task per tile, or groups of tiles for one batched GPU call (ufm_coreg.execute.groups)
        tile_fn, rounds = plan_rounds(tasks, spec, ex, tcfg.batch_size)
        done = 0
        for batch in rounds:
            check_cancelled(reporter)
            for res in flatten_results(ex.map(tile_fn, batch)):
                results[res.tile_id] = res
                done += 1
            match_stage.progress(done / len(tasks), f"matched {done}/{len(tasks)} tiles")
        check_cancelled(reporter)
    finally:
        if own_executor:
            ex.close()
        elif callable(getattr(ex, "release_readers", None)):
            ex.release_readers()  # rasters a cluster's workers kept open for this run
    timer.lap("match")

    # 4b. pair-level search (ufm_coreg.matching.pair_search): a tile that found too little (on a scene
    # of one tile: the scene) is matched again as one pair, the matcher's full cascade and dense templates
    from .matching.pair_search import MAX_RESEARCHED_TILES, needs_pair_search, research_tile

    # only for UFM, whose scene tiles run without its pair-level cascade (SCENE_TILE_OPTIONS); the other
    # matchers match a tile as they match a pair (dense templates added to a classical run turned an
    # unmatchable S1 VH / clouded S2 NIR pair into "aligned": tests/trust/test_refusals.py)
    redo = sorted((t for t in tasks if mname == "ufm" and spec.instance is None
                   and needs_pair_search(results.get(t.tile.id), t.min_valid)),
                  key=lambda t: -results[t.tile.id].valid_fraction)[:MAX_RESEARCHED_TILES]
    pair_searched = []
    for t in redo:
        check_cancelled(reporter)
        reporter.progress(0.75, f"pair-level search of tile {t.tile.id} ({results[t.tile.id].n_matches} matches)")
        new = research_tile(t, pair_spec)
        pair_searched.append({"tile_id": t.tile.id, "n_before": results[t.tile.id].n_matches,
                              "n_after": new.n_matches, **new.extras.get("pair_search", {})})
        if new.n_matches > results[t.tile.id].n_matches:
            results[t.tile.id] = new
    if redo:
        timer.lap("pair search")

    failed = [r for r in results.values() if r.status.startswith("failed")]
    if failed:
        warn(f"{len(failed)} of {len(results)} tiles failed in the matcher (first: {failed[0].status})")
        if len(failed) == len(results):
            raise CoregistrationError(
                f"the {mname} matcher failed on every tile ({failed[0].status}); try another --matcher"
            )

    # 5. GCPs, masks, filtering, de-duplication, fit --------------------------------------------------
    from .geo.quality import independent_gcps, outlier_survival
    from .geo.transforms import ShiftTransform

    reporter.progress(0.76, "filtering GCPs and fitting the transform")
    by_id = {t.id: t for t in selected}
    if warp is None:
        sets = [GCPSet.from_match(r.match_result(), (by_id[r.tile_id].col, by_id[r.tile_id].row), r.tile_id,
                                  (by_id[r.tile_id].col + offset[0], by_id[r.tile_id].row + offset[1]))
                for r in results.values() if r.n_matches]
    else:  # moving keypoints through the tiles' warp into the work grid's own frame
        from .execute.tasks import moving_to_work
        from .matching.base import MatchResult

        task_of = {t.tile.id: t for t in tasks}
        sets = []
        for r in results.values():
            if r.n_matches:
                m = r.match_result()
                moved = MatchResult(moving_to_work(task_of[r.tile_id], m.keypoints0), m.keypoints1, m.confidence,
                                    m.sigma2, m.extras)
                sets.append(GCPSet.from_match(moved, (by_id[r.tile_id].col, by_id[r.tile_id].row), r.tile_id,
                                              (0.0, 0.0)))
    raw = GCPSet.concat(sets)
    n_raw = len(raw)
    qcfg = cfg.quality
    context = {"max_shift": dict(spec.options).get("max_shift"), "modalities": [mod_m, mod_r],
               "modality_sources": {"moving": src_m, "reference": src_r}, "matcher": mname,
               "masks": bool(masks and masks.any()), "work_res": grid.res, "coarse": coarse,
               "rotation": rotation, "rotation_deg": rotation["rotation_deg"] if warp is not None else 0.0,
               "global_shifts": [] if warp is not None else
               [[g[0] + offset[0], g[1] + offset[1]] for g in
                (r.extras.get("global_shift") for r in results.values()) if isinstance(g, list)]}

    def tile_rows_for(final_set):
        kept_per_tile = {}
        for tid in final_set.tile_id.tolist():
            kept_per_tile[tid] = kept_per_tile.get(tid, 0) + 1
        rows = []
        for t in tiles:
            status, est = statuses[t.id]
            r = results.get(t.id)
            row = {"id": t.id, "window": t.to_dict(), "valid_fraction_estimate": round(est, 4)}
            if r is not None:
                row.update(status=r.status, valid_fraction=round(r.valid_fraction, 4), n_matches=r.n_matches,
                           n_kept=kept_per_tile.get(t.id, 0), seconds=round(r.seconds_read + r.seconds_match, 4))
            else:
                row.update(status=status, n_matches=0, n_kept=0)
            rows.append(row)
        return rows

    def build_report(verdict, T_fit, applied, final_set, n_after, fit_rep, accuracy, stages, rows):
        solution = Solution(grid, applied.to_dict(), mov_grid, ref_grid).to_dict() if applied is not None else None
        return {
            "format": REPORT_FORMAT,
            "version": REPORT_VERSION,
            "status": verdict.status,
            "inputs": {"moving": {**mov.summary(), "bands": list(mov_bands.bands), "band_choice": mov_bands.reason},
                       "reference": {**ref.summary(), "bands": list(ref_bands.bands),
                                     "band_choice": ref_bands.reason}},
            "modalities": {"moving": {"modality": mod_m, "source": src_m, "reason": why_m},
                           "reference": {"modality": mod_r, "source": src_r, "reason": why_r}},
            "work_grid": {**grid.to_dict(), **{k: v for k, v in grid_info.items()}, "crs": _crs_str(grid.crs_wkt)},
            "matcher": {"name": mname, "reason": mreason, "weights": mcfg.weights, "device": mcfg.device,
                        "options": dict(spec.options), "executor": getattr(ex, "name", type(ex).__name__)},
            "masks": masks.report if masks else None,
            "coarse_search": coarse,
            "rotation_search": rotation,
            "pair_search": pair_searched or None,
            "tiles": {"n_total": len(tiles), "n_selected": len(selected),
                      "n_matched": sum(1 for r in results.values() if r.n_matches),
                      "tile_size": tcfg.tile_size, "tile_overlap": tcfg.tile_overlap, "items": rows},
            "gcps": {"n_raw": n_raw, "n_after_filters": n_after, "n_final": len(final_set), "stages": stages},
            "fit": fit_rep,
            "accuracy": accuracy,
            "timings": {},
            "outputs": {},
            "verdict": verdict.to_dict(),
            "config": cfg.to_dict() if isinstance(mcfg.matcher, str) else None,
            "solution": solution,
        }

    stages: list = []
    kept = raw
    try:
        if n_raw == 0:
            raise TooFewGCPsError(
                f"the {mname} matcher found no match in {len(results)} tiles; the images may not share content "
                "(wrong files, clouds, very different sensors): try another --matcher or set the modalities"
            )
        unmasked, mstage = trust.drop_masked(raw, masks)
        kept, filt = filter_gcps(unmasked, _small_scene_filter(cfg.filter, grid))
        stages = ([mstage] if mstage else []) + (list(filt.get("stages", [])) if isinstance(filt, dict) else [])
        kept, dedup = independent_gcps(kept, qcfg.duplicate_radius_px)
        stages.append(dedup)
        uncapped = kept
        kept, cap = _cap_gcps(kept, fit_cfg.max_points, grid)
        if cap:
            stages.append(cap)
        support = max([float(r.extras.get("support_px") or 0.0) for r in results.values()] + [0.0])
        T, fit_rep = _fit(kept, fit_cfg, warnings, support)
    except TooFewGCPsError as exc:
        # refused before any fit: the evidence (tile map, counts) still goes to an explicit report
        rows = tile_rows_for(GCPSet.empty())
        verdict = trust.refused(str(exc), warnings, {**context, "tiles": rows},
                                {"gcps": {"n_raw": n_raw, "n_independent": len(kept) if stages else 0}})
        report = build_report(verdict, None, None, GCPSet.empty(), len(kept) if stages else 0, {}, {}, stages, rows)
        report["forced"] = False  # nothing was fitted: there is nothing --force could write
        written = trust.write_evidence(cfg, targets, report, grid, rows, None, timer)
        err = TooFewGCPsError(trust.refusal_message(verdict))
        err.result = CoregResult("refused", None, GCPSet.empty(), report, written)
        raise err from exc
    final, rej_info = _reject(T, kept, fit_cfg.reject_k)
    if 0 < len(final) < len(kept):
        # refit the chosen kind on the survivors (the model choice stands: no second cross-validation)
        from .geo.transforms import fit_transform

        try:
            T = fit_transform(T.kind, final.ref_xy, final.mov_xy, final.weights())
            fit_rep["refit_after_rejection"] = {"n_points": len(final)}
        except TooFewGCPsError:
            final = kept  # keep the fit on the filtered set
    elif len(final) == 0:
        final = kept
    stages.append({"name": "model rejection", "k": fit_cfg.reject_k, "n_in": len(kept), "n_out": len(final),
                   **{k: v for k, v in rej_info.items() if k not in ("name",)}})
    timer.lap("fit")
    accuracy = _accuracy(T, final, grid)
    if accuracy["rmse_px"] is not None and accuracy["rmse_px"] > 1.0:
        warn(f"the residual RMSE is {accuracy['rmse_px']:.2f} px: the fit may be poor; check the GCP export")
    log.info("fitted %s on %d GCPs: RMSE %.3f px", T.kind, len(final), accuracy["rmse_px"] or float("nan"))

    # 6. verdict (ufm_coreg.geo.quality) and report ------------------------------------------------------
    reporter.progress(0.78, "checking the evidence")
    sims = trust.similarity_samples(tasks, final, T, grid, (mod_m, mod_r), qcfg.similarity_tiles, qcfg.similarity)
    rows = tile_rows_for(final)
    prior = list(warnings)
    verdict = trust.judge(final, T, qcfg, coverage, (mod_m, mod_r), n_raw, dedup, sims, prior,
                          {**context, "tiles": rows}, inlier_ratio=outlier_survival(stages),
                          tile_gcps=uncapped if len(uncapped) > len(kept) else None)
    for w in verdict.warnings[len(prior):]:
        log.warning(w, extra=REPORTED)
        reporter.warning(w)
    refused = verdict.status == "refused"
    if refused and qcfg.force:
        applied = T
        verdict.applied = "fitted"
        verdict.evidence["forced"] = True
        warn_msg = "forced: the output is written although the verdict is refused (--force)"
        verdict.warnings.append(warn_msg)
        reporter.warning(warn_msg)
    elif verdict.already_aligned:
        applied = ShiftTransform(np.zeros(2))
        reporter.info(verdict.reasons[0])
    else:
        applied = None if refused else T
    fit_rep = {**fit_rep, "applied": verdict.applied}
    report = build_report(verdict, T, applied, final, len(kept), fit_rep, accuracy, stages, rows)
    # a --force output says so at the top of its report (and in its raster's tags, FORCED_TAGS)
    report["forced"] = bool(refused and qcfg.force)
    timer.lap("verdict")
    if refused and not qcfg.force:
        written = trust.write_evidence(cfg, targets, report, grid, rows, verdict.evidence.get("tiles"), timer)
        from .errors import RefusedError

        few = bool(verdict.reasons) and verdict.reasons[0].startswith("only ") and "independent GCPs" in verdict.reasons[0]
        exc = (TooFewGCPsError if few else RefusedError)(trust.refusal_message(verdict))
        exc.result = CoregResult("refused", T, final, report, written)
        raise exc

    # 7. outputs (atomic) -------------------------------------------------------------------------------
    written: dict[str, str] = {}
    write_stage = Stage(reporter, 0.8, 0.97)
    with AtomicOutputs() as outs, _write_errors():
        if "raster" in targets:
            o = cfg.output
            if o.no_resample:
                corrected = corrected_geotransform(mov_grid, grid, applied)
                summary = write_no_resample(mov.path, corrected, targets["raster"], outs, o.format,
                                            dict(o.creation_options), o.block_size, write_stage,
                                            tags=result_tags(report))
            else:
                summary = write_aligned(mov.path, ref_grid, grid, applied, targets["raster"], outs, o.resampling,
                                        o.format, dict(o.creation_options), o.block_size, write_stage,
                                        tags=result_tags(report))
            written["raster"] = str(targets["raster"])
            report["outputs"]["raster"] = summary
        timer.lap("write")
        check_cancelled(reporter)
        reporter.progress(0.97, "writing exports and the report")
        _write_exports(targets, outs, final, T, grid, mov, written, ref_grid, applied)
        for k in ("points", "gcps", "gcp_csv", "vrt"):
            if k in written:
                report["outputs"][k] = written[k]
        if "report" in targets or "tile_map" in targets:
            trust.stage_tile_map(cfg, targets, outs, report, grid, rows, verdict.evidence.get("tiles"),
                                 verdict.status != "aligned", written)
        timer.lap("exports")
        report["timings"] = timer.done()
        if "report" in targets:
            written["report"] = str(targets["report"])
            report["outputs"]["report"] = written["report"]
            write_json(outs.temp_for(targets["report"]), report)
        check_cancelled(reporter)
        outs.commit()
    _check_inputs_untouched(mov, ref)
    reporter.progress(1.0, "done")
    return CoregResult(verdict.status, T, final, report, written, applied_transform=applied)


def result_tags(report: dict) -> dict:
    """Dataset metadata of an aligned raster that says how it was made: ``UFM_COREG_VERDICT``
    (aligned, aligned-with-warnings, refused) and, for a ``--force`` output, ``UFM_COREG_FORCED=YES``
    with the first reason of the refusal."""
    verdict = report.get("verdict") or {}
    tags = {"UFM_COREG_VERDICT": str(verdict.get("status") or report.get("status"))}
    if report.get("forced"):
        tags["UFM_COREG_FORCED"] = "YES"
        reasons = verdict.get("reasons") or []
        if reasons:
            tags["UFM_COREG_REFUSED_BECAUSE"] = str(reasons[0])
    return tags


class _write_errors:
    """Turn OS/GDAL write failures (disk full, permissions) into one-line OutputErrors."""

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        from rasterio.errors import RasterioError

        from .errors import OutputError, UfmError

        if exc_type is not None and issubclass(exc_type, (OSError, RasterioError)) and not issubclass(exc_type, UfmError):
            raise OutputError(
                f"could not write the outputs ({str(exc).splitlines()[0] if str(exc) else exc_type.__name__}); "
                "check the free disk space and the permissions of the output folder"
            ) from exc
        return False


def _crs_str(wkt: str) -> str:
    from pyproj import CRS

    c = CRS.from_wkt(wkt)
    epsg = c.to_epsg()
    return f"EPSG:{epsg}" if epsg else c.name


def _check_inputs_untouched(*infos) -> None:
    for info in infos:
        try:
            if os.stat(info.path).st_mtime != info.mtime:
                log.error("input %s changed during the run (another program wrote to it?)", info.path)
        except OSError:
            pass


# --------------------------------------------------------------------------------------------------
# apply_solution
# --------------------------------------------------------------------------------------------------


def apply_solution(solution, moving, output, config=None, progress=None, **overrides) -> CoregResult:
    """Re-apply a saved solution (a report path or dict) to ``moving`` and write ``output``.

    ``moving`` must be on the grid of the solution's moving raster (same CRS, geotransform and size:
    another band or file of the same acquisition). Output options (``resampling``, ``format``,
    ``creation_options``, ``no_resample``, ``overwrite``, ``block_size``) come from ``config``/
    ``overrides``; the output grid is the solution's (the reference grid).
    """
    from .geo.grid import GridSpec
    from .geo.raster import gdal_env, open_raster
    from .geo.report import load_solution
    from .geo.warp import AtomicOutputs, check_output_path, corrected_geotransform, write_aligned, write_no_resample

    cfg = _make_config(config, overrides)
    reporter = progress or NullReporter()
    timer = _Timer()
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
        with AtomicOutputs() as outs, _write_errors():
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
    from .geo.gcps import GCPSet

    return CoregResult("aligned", T, GCPSet.empty(), report, {"raster": str(target)})
