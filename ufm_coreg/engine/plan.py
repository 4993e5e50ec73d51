"""Stages 1-3: the inputs and outputs, the work grid and its tiles, the modalities and the matcher.

- :func:`open_inputs`: both rasters opened and checked, the band of each side, every output path
  validated before any work (:func:`plan_outputs`), the fit candidates an output without resampling allows.
- :func:`plan_tiles`: the work grid over the overlap, the valid coverage, the tiles
  (``cfg.tiling.tile_size`` / ``tile_overlap``; too-little-valid tiles skipped, the rest capped evenly
  at ``max_tiles``).
- :func:`choose_matcher`: the modality of each side (given, or guessed from a probe tile at the
  centre, :func:`resolve_modality`) and the matcher (:func:`resolve_matcher`) with the options of its
  scene tiles (``matching.registry.scene_tile_options``: UFM's ``scene`` preset, its guided step from
  the tile plan) and of the pair-level search (the options as given: the matcher's own cascade).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError, NoOverlapError
from .state import RunState, Side

__all__ = ["open_inputs", "plan_outputs", "plan_tiles", "choose_matcher", "resolve_matcher", "resolve_modality"]


def open_inputs(s: RunState) -> None:
    """Stage 1: ``mov``/``ref``, ``mov_bands``/``ref_bands``, ``targets`` and ``fit_cfg``."""
    from ..geo.grid import same_crs
    from ..geo.raster import open_raster, select_band_pair

    cfg, reporter = s.cfg, s.reporter
    reporter.progress(0.0, "opening the rasters")
    s.mov = open_raster(s.moving_path, "moving")
    s.ref = open_raster(s.reference_path, "reference")
    # the band of each side: the user's, the only one, or chosen by the band descriptions
    s.mov_bands, s.ref_bands = select_band_pair(s.mov, s.ref, cfg.input.moving_band, cfg.input.reference_band,
                                                cfg.input.moving_rgb, cfg.input.reference_rgb)
    reporter.info(f"matching moving {s.mov_bands.reason} onto reference {s.ref_bands.reason}")
    s.targets = plan_outputs(cfg, s.output, [s.mov.path, s.ref.path])
    if cfg.output.no_resample:
        if not same_crs(s.mov.crs_wkt, s.ref.crs_wkt):
            raise ConfigError(
                "--no-resample needs the moving raster in the reference CRS; reproject it first or drop --no-resample"
            )
        if cfg.fit.transform not in ("shift", "affine") and cfg.fit.transform != "auto":
            raise ConfigError(
                f"--no-resample works only with --transform shift or affine, not {cfg.fit.transform}"
            )
    s.fit_cfg = cfg.fit
    if cfg.output.no_resample and s.fit_cfg.transform == "auto":
        # the corrected geotransform must be exact: only shift/affine are candidates
        cands = tuple(c for c in s.fit_cfg.candidates if c in ("shift", "affine")) or ("shift", "affine")
        s.fit_cfg = replace(s.fit_cfg, candidates=cands)
    s.timer.lap("open")


def plan_outputs(cfg, output, inputs: list[str]) -> dict[str, Path]:
    """kind -> validated Path for every output of this run."""
    from ..geo.warp import check_output_path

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


def plan_tiles(s: RunState) -> None:
    """Stage 2: the grids, ``coverage``, ``tiles``, the ``selected`` tiles and every tile's status."""
    from ..geo.grid import GridSpec, plan_work_grid
    from ..geo.tiling import lay_tiles, read_coverage, select_tiles

    mov, ref, tcfg = s.mov, s.ref, s.cfg.tiling
    s.reporter.progress(0.01, "planning the work grid")
    s.mov_grid, s.ref_grid = GridSpec.of_raster(mov), GridSpec.of_raster(ref)
    s.grid, s.grid_info = plan_work_grid(s.mov_grid, s.ref_grid, s.cfg.input.work_resolution, mov.path, ref.path)
    grid = s.grid
    s.tiles = lay_tiles(grid.width, grid.height, tcfg.tile_size, tcfg.tile_overlap)
    s.coverage = coverage = read_coverage(mov.path, s.mov_bands, ref.path, s.ref_bands, grid)
    if not coverage.valid.any():
        raise NoOverlapError(
            f"the overlap of {mov.name} and {ref.name} holds no pixel valid in both (moving valid "
            f"{coverage.moving_fraction:.0%}, reference valid {coverage.reference_fraction:.0%} of the overlap); "
            "check the nodata values and masks, or give rasters whose valid data overlap"
        )
    s.selected, s.statuses = select_tiles(s.tiles, coverage, tcfg.min_valid, tcfg.max_tiles)
    if not s.selected:
        best = max(f for _, f in s.statuses.values())
        raise NoOverlapError(
            f"no tile of {tcfg.tile_size} px has {tcfg.min_valid:.0%} valid data in both rasters (best {best:.0%}); "
            "lower --min-valid or --tile-size"
        )
    s.reporter.info(f"work grid {grid.width}×{grid.height} px at {grid.res:g}; "
                    f"{len(s.selected)} of {len(s.tiles)} tiles to match")
    s.timer.lap("plan")


def choose_matcher(s: RunState) -> None:
    """Stage 3: ``sides`` (the modality of each side) and the matcher: its name, reason and specs."""
    m_sample, r_sample = _probe_samples(s)
    sides = {"moving": (s.cfg.input.moving_modality, s.mov, s.mov_bands, m_sample),
             "reference": (s.cfg.input.reference_modality, s.ref, s.ref_bands, r_sample)}
    for side, args in sides.items():
        s.sides[side] = Side(*resolve_modality(*args))
    for side, choice in s.sides.items():
        if choice.source == "guessed":
            s.reporter.info(f"{side} modality guessed: {choice.reason}")
    _matcher_specs(s)
    s.reporter.info(f"matcher: {s.matcher_name} ({s.matcher_reason})")
    s.timer.lap("prepare")


def _probe_samples(s: RunState) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels of both sides in the selected tile nearest the work grid's centre."""
    from ..execute.tasks import MatcherSpec, TileTask, read_tile_pair

    grid, tcfg = s.grid, s.cfg.tiling
    centre = np.array([grid.width / 2.0, grid.height / 2.0])
    probe = min(s.selected, key=lambda t: float(np.hypot(*(np.array(t.centre) - centre))))
    probe_task = TileTask(probe, (s.mov.path, s.mov_bands.bands), (s.ref.path, s.ref_bands.bands), grid,
                          ("optical", "optical"), MatcherSpec("none"), tcfg.min_valid, "bilinear",
                          s.cfg.input.gdal_cache_mb)
    m_img, m_valid, r_img, r_valid = read_tile_pair(probe_task)
    m_sample = m_img[m_valid] if m_img.ndim == 2 else m_img[m_valid].reshape(-1)
    r_sample = r_img[r_valid] if r_img.ndim == 2 else r_img[r_valid].reshape(-1)
    return m_sample, r_sample


def _matcher_specs(s: RunState) -> None:
    from ..execute.tasks import MatcherSpec

    mcfg = s.cfg.matching
    if not isinstance(mcfg.matcher, str):  # a matcher object given through the Python API
        s.matcher_name = getattr(mcfg.matcher, "name", type(mcfg.matcher).__name__)
        s.matcher_reason = "matcher object given"
        s.spec = s.pair_spec = MatcherSpec(s.matcher_name, instance=mcfg.matcher)
        return
    from ..matching.registry import check_matcher_options, scene_tile_options

    s.matcher_name, s.matcher_reason = resolve_matcher(mcfg, s.modalities)
    options = dict(mcfg.matcher_options)
    if mcfg.max_shift is not None:
        options.setdefault("max_shift", float(mcfg.max_shift))
    check_matcher_options(s.matcher_name, options)
    pair_options = dict(options)  # the pair-level search's: the matcher's own cascade
    options = scene_tile_options(s.matcher_name, options, len(s.selected), s.cfg.tiling.tile_size,
                                 s.fit_cfg.max_points)
    s.spec = MatcherSpec(s.matcher_name, mcfg.weights, mcfg.device, tuple(sorted(options.items())))
    s.pair_spec = MatcherSpec(s.matcher_name, mcfg.weights, mcfg.device, tuple(sorted(pair_options.items())))


def resolve_matcher(matching, modalities: tuple[str, str] | None = None) -> tuple[str, str]:
    """``(name, reason)`` of the matcher to run for a :class:`~ufm_coreg.config.MatchingConfig`;
    ``auto`` depends on the (moving, reference) modalities and on the shipped weights
    (:func:`ufm_coreg.matching.registry.resolve_auto_matcher`)."""
    name = matching.matcher
    if name != "auto":
        return name, "chosen by the user"
    from ..matching.registry import resolve_auto_matcher

    return resolve_auto_matcher(modalities)


def resolve_modality(requested: str, info, bands, sample) -> tuple[str, str, str]:
    """``(modality, source, reason)``: the user's choice or a guess from the data and names."""
    from ..modalities import get_modality, guess_modality

    if requested and requested != "auto":
        return get_modality(requested).name, "given", "set by the user"
    desc = info.descriptions[bands.bands[0] - 1] if len(bands.bands) == 1 else None
    mod, reason = guess_modality(sample, name=Path(info.path).name, band_description=desc)
    return mod, "guessed", reason
