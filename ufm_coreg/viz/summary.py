"""``summary_figure``: one picture of a run (overlay before/after, residual vectors, tile map, numbers)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..errors import ConfigError, InputError
from ._base import DisplayGrid, _finish, _get, _new_figure, _placeholder, log, read_display
from .images import _draw_overlay
from .maps import _residual_vectors, plot_residuals, plot_tile_map


def _report_of(result_or_report) -> dict:
    if isinstance(result_or_report, Mapping):
        return dict(result_or_report)
    rep = getattr(result_or_report, "report", None)
    if isinstance(rep, Mapping):
        return dict(rep)
    if isinstance(result_or_report, (str, Path)):
        import json

        return json.loads(Path(result_or_report).read_text())
    raise InputError("summary_figure needs a CoregResult, a report dict or a report JSON path")


def _summary_text(rep: Mapping) -> str:
    """The key numbers of a report on one line (missing entries left out)."""
    parts = []
    for label, keys, fmt in (
        ("status", ("status",), "{}"),
        ("verdict", ("verdict.status", "verdict"), "{}"),
        ("matcher", ("matcher.name", "matcher"), "{}"),
        ("transform", ("fit.chosen", "transform.kind"), "{}"),
        ("GCPs", ("accuracy.n_gcps", "gcps.n_final", "n_gcps"), "{}"),
        ("RMSE", ("accuracy.rmse_px", "rmse_px"), "{:.3f} px"),
        ("CE90", ("accuracy.ce90_px",), "{:.3f} px"),
        ("mean shift", ("accuracy.mean_shift_px", "shift_px"), "{}"),
    ):
        v = _get(rep, *keys)
        if v is None or isinstance(v, Mapping):
            continue
        if isinstance(v, (list, tuple)):
            v = "(" + ", ".join(f"{float(x):+.2f}" for x in v) + ") px"
            fmt = "{}"
        try:
            parts.append(f"{label} {fmt.format(v)}")
        except (ValueError, TypeError):
            parts.append(f"{label} {v}")
    return " \u00b7 ".join(parts)


def summary_figure(
    result_or_report,
    path=None,
    *,
    moving=None,
    reference=None,
    aligned=None,
    gcps=None,
    transform=None,
    moving_band: int | None = None,
    reference_band: int | None = None,
    max_size: int = 600,
):
    """One figure for a run: before/after checkerboard, residual vectors at the GCPs, tile map, and
    the key numbers (status, verdict, transform, GCPs, RMSE). Used by ``ufm-coreg --plot``.

    ``result_or_report``: a :class:`~ufm_coreg.api.CoregResult`, its ``report`` dict or a report JSON
    path. Raster paths, GCPs and the transform are taken from the result/report unless given:
    ``moving``/``reference``/``aligned`` paths, ``gcps`` (GCPSet or dict ``ref_xy``/``mov_xy``),
    ``transform`` (a Transform or its dict). Everything is read decimated (``max_size`` px a side).
    Panels whose inputs are missing say so instead of failing.
    """
    rep = _report_of(result_or_report)
    res = None if isinstance(result_or_report, (Mapping, str, Path)) else result_or_report
    moving = moving or _get(rep, "inputs.moving.path", "moving.path", "moving")
    reference = reference or _get(rep, "inputs.reference.path", "reference.path", "reference")
    aligned = aligned or getattr(res, "output", None) or _get(rep, "outputs.raster", "output")
    if isinstance(aligned, Mapping):  # the report's raster summary
        aligned = aligned.get("path") or aligned.get("raster") or aligned.get("output")
    def _band(side):
        b = _get(rep, f"inputs.{side}.bands", f"inputs.{side}.band", default=1)
        return int((b[0] if isinstance(b, (list, tuple)) and b else b) or 1)

    mb = moving_band or _band("moving")
    rb = reference_band or _band("reference")
    if gcps is None:
        gcps = getattr(res, "gcps", None)
        if gcps is None and isinstance(rep.get("gcps"), Mapping) and "ref_xy" in rep["gcps"]:
            gcps = rep["gcps"]  # the report itself holds only counts; coordinates come from the result
    transform = transform if transform is not None else (
        getattr(res, "transform", None) or _get(rep, "solution.transform", "transform"))
    wg = _get(rep, "work_grid", "grid", "grids.work")
    grid = DisplayGrid.from_dict(wg) if isinstance(wg, Mapping) and "transform" in wg else None

    def _exists(p):
        return isinstance(p, (str, Path)) and Path(p).exists()

    fig = _new_figure((12.0, 10.0))
    fig.get_layout_engine().set(w_pad=0.1, wspace=0.08)
    axes = fig.subplots(2, 2)
    text = _summary_text(rep)
    # 1-2: before / after overlay on the reference grid
    if _exists(reference) and _exists(moving):
        rgrid = DisplayGrid.from_raster(reference)
        ref, sc = read_display(reference, band=rb, grid=rgrid, max_size=max_size)
        mov, _ = read_display(moving, band=mb, grid=rgrid, max_size=max_size)
        _draw_overlay(axes[0][0], ref, mov, "checkerboard", 8, 0.5, sc, "before: reference vs moving")
        if _exists(aligned):
            ali, _ = read_display(aligned, band=mb, grid=rgrid, max_size=max_size)
            _draw_overlay(axes[0][1], ref, ali, "checkerboard", 8, 0.5, sc, "after: reference vs aligned")
        else:
            _placeholder(axes[0][1], "after: no aligned raster written")
    else:
        _placeholder(axes[0][0], "before: moving/reference rasters not found")
        _placeholder(axes[0][1], "after: moving/reference rasters not found")
    # 3: residual vectors
    bg = reference if _exists(reference) and grid is not None else None
    if gcps is not None and len(_residual_vectors(gcps, None, None)[0]) > 0:  # coordinates known
        inl = None
        if isinstance(gcps, Mapping) and gcps.get("inlier") is not None:
            inl = gcps["inlier"]
        t = transform if transform is None or callable(transform) else None
        if isinstance(transform, Mapping):
            from ..geo.transforms import Transform

            try:
                t = Transform.from_dict(transform)
            except (ConfigError, KeyError, TypeError, ValueError) as exc:  # another format version
                log.warning("residual plot shows raw displacements: cannot rebuild the transform (%s)", exc)
        plot_residuals(gcps, t, inliers=inl, background=bg, background_band=rb, grid=grid,
                       max_size=max_size, ax=axes[1][0])
    else:
        _placeholder(axes[1][0], "residuals: no GCP coordinates (the report holds only counts;\n"
                                 "pass the CoregResult or gcps=)")
    # 4: tile map
    if rep.get("tiles"):
        plot_tile_map(rep, background=bg, background_band=rb, grid=grid, max_size=max_size, ax=axes[1][1])
    else:
        _placeholder(axes[1][1], "tiles: the report lists no tiles")
    fig.suptitle("ufm-coreg summary" + (f"\n{text}" if text else ""), fontsize=11)
    return _finish(fig, path)
