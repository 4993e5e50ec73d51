"""Stages 10-11: the transform fit and the model-based rejection.

- :func:`fit_transform`: ``T`` on the kept GCPs (:func:`fit`): the configured kind, or for ``auto`` the
  buffered cross-validated choice (:func:`ufm_coreg.geo.transforms.select_transform`) with a TPS or
  poly3 kept only when other parts of the scene confirm it (:func:`confirm_by_regions`); too few GCPs
  raise :class:`~ufm_coreg.errors.TooFewGCPsError` unless ``--fallback shift``.
- :func:`reject_outliers`: GCPs far from ``T`` removed (:func:`ufm_coreg.geo.filtering.reject_by_model`),
  the chosen kind refitted on the survivors (not re-selected), the accuracy figures (:func:`accuracy`).
"""
from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..errors import TooFewGCPsError
from ..geo.reasons import Reason
from .state import RunState

log = logging.getLogger(__name__)

__all__ = ["fit_transform", "fit", "confirm_by_regions", "reject_outliers", "accuracy", "displacement_stats"]


def fit_transform(s: RunState) -> None:
    """Stage 10: ``T`` and ``fit_rep``; a shift fallback adds its warning to ``warnings``."""
    support = max([float(r.extras.get("support_px") or 0.0) for r in s.results.values()] + [0.0])
    s.T, s.fit_rep = fit(s.kept, s.fit_cfg, s.warnings, support)


def fit(gcps, fit_cfg, warnings: list, support_px: float = 0.0) -> tuple[Any, dict]:
    """Fit ``T`` on the kept GCPs; returns ``(T, fit report)``. ``support_px``: the matcher's patch or
    template side, the least spatial-CV buffer (matches closer than it share pixels)."""
    from ..geo.transforms import MIN_POINTS, fit_transform as fit_kind, select_transform

    w = gcps.weights()
    kind = fit_cfg.transform
    n = len(gcps)
    try:
        if n < fit_cfg.min_gcps:
            raise TooFewGCPsError(Reason(
                "too_few_gcps",
                f"only {n} good GCPs survived filtering, fewer than the {fit_cfg.min_gcps} required; "
                "the images may not overlap in content or differ too much: try more tiles (--max-tiles), "
                "a lower --min-valid, another --matcher, or --fallback shift", n_gcps=n, min_gcps=fit_cfg.min_gcps))
        if kind == "auto":
            T, rep = select_transform(gcps.ref_xy, gcps.mov_xy, w, candidates=fit_cfg.candidates,
                                      min_buffer_px=support_px)
            rep = dict(rep)
            rep["cv"] = {**rep.get("cv", {}), "matcher_support_px": support_px or None}
            T, rep = confirm_by_regions(T, rep, gcps, w, fit_cfg.candidates, support_px)
        else:
            T = fit_kind(kind, gcps.ref_xy, gcps.mov_xy, w)
            rep = {"chosen": kind, "reason": "set by the user", "cv_rmse_px": {}, "n_points": n}
        rep["fallback_used"] = False
        return T, rep
    except TooFewGCPsError as exc:
        if fit_cfg.fallback != "shift" or n < MIN_POINTS["shift"]:
            raise
        T = fit_kind("shift", gcps.ref_xy, gcps.mov_xy, w)
        msg = Reason("fallback_shift", f"fallback to a shift: {exc}", n_gcps=n)
        warnings.append(msg)
        return T, {"chosen": "shift", "reason": msg, "cv_rmse_px": {}, "n_points": n, "fallback_used": True}


def _region_kinds(gcps, support_px) -> tuple:
    from ..geo.filtering import REGION_KINDS
    from ..geo.spatial_cv import cv_buffer_px
    from ..geo.transforms import KINDS

    if support_px and cv_buffer_px(gcps.ref_xy, support_px) < support_px:
        # the scene is too small for the neighbourhood CV to leave out the matcher's support (its
        # buffer is capped at a fifth of the extent): every kind above a shift needs the regions
        return tuple(k for k in KINDS if k != "shift")
    return REGION_KINDS


def confirm_by_regions(T, rep, gcps, w, candidates, support_px):
    """Keep a TPS or poly3 that ``--transform auto`` chose only when GCPs in *other* parts of the scene
    confirm it (:func:`ufm_coreg.geo.filtering.region_holdout`: each quarter of the GCPs predicted from
    the rest): its region-held-out RMSE must be at least ``REL_GAIN`` lower than that of the best
    simpler candidate; otherwise the choice is made again without it (``rep["region_check"]``). On a
    scene too small for the neighbourhood CV to leave out the matcher's support (``support_px``
    above the capped CV buffer) an affine and a poly2 need the same confirmation."""
    from ..geo.filtering import region_holdout
    from ..geo.spatial_cv import cv_buffer_px
    from ..geo.transforms import KINDS, REL_GAIN, select_transform

    checks = []
    kinds = _region_kinds(gcps, support_px)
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


def _reject(T, gcps, k):
    """Adapter over :func:`ufm_coreg.geo.filtering.reject_by_model` (GCPSet or (set, info) or a mask)."""
    from ..geo.filtering import reject_by_model

    out = reject_by_model(T, gcps, k)
    info = {}
    if isinstance(out, tuple):
        out, info = out[0], (out[1] if len(out) > 1 else {})
    if isinstance(out, np.ndarray) and out.dtype == bool:
        out = gcps.subset(out)
    return out, (info if isinstance(info, dict) else {"info": info})


def reject_outliers(s: RunState) -> None:
    """Stage 11: ``final`` (the GCPs the fit keeps), ``T`` refitted on them, ``accuracy``."""
    from ..geo.transforms import fit_transform as fit_kind

    kept, k = s.kept, s.fit_cfg.reject_k
    final, rej_info = _reject(s.T, kept, k)
    if 0 < len(final) < len(kept):
        # refit the chosen kind on the survivors (the model choice stands: no second cross-validation)
        try:
            s.T = fit_kind(s.T.kind, final.ref_xy, final.mov_xy, final.weights())
            s.fit_rep["refit_after_rejection"] = {"n_points": len(final)}
        except TooFewGCPsError:
            final = kept  # keep the fit on the filtered set
    elif len(final) == 0:
        final = kept
    s.final = final
    s.stages.append({"name": "model rejection", "k": k, "n_in": len(kept), "n_out": len(final),
                     **{key: v for key, v in rej_info.items() if key not in ("name",)}})
    s.timer.lap("fit")
    s.accuracy = accuracy(s.T, final, s.grid)
    rmse = s.accuracy["rmse_px"]
    if rmse is not None and rmse > 1.0:
        s.warn(Reason("high_residual_rmse",
                      f"the residual RMSE is {rmse:.2f} px: the fit may be poor; check the GCP export",
                      rmse_px=float(rmse)))
    log.info("fitted %s on %d GCPs: RMSE %.3f px", s.T.kind, len(final), rmse or float("nan"))


def displacement_stats(T, grid) -> dict:
    """Mean and max of ``T(p) - p`` over an 11×11 lattice of the work grid."""
    xs = np.linspace(0, grid.width - 1, 11)
    ys = np.linspace(0, grid.height - 1, 11)
    gx, gy = np.meshgrid(xs, ys)
    p = np.stack([gx.ravel(), gy.ravel()], 1)
    d = T(p) - p
    r = np.hypot(d[:, 0], d[:, 1])
    return {"mean_shift_px": d.mean(0).tolist(), "max_shift_px": float(r.max()),
            "mean_shift_map": (d.mean(0) * grid.res).tolist()}


def accuracy(T, gcps, grid) -> dict:
    """``report["accuracy"]``: residuals of the GCPs the fit used and the displacement ``T`` gives."""
    from ..geo.transforms import ce90, residuals, rmse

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
    out.update(displacement_stats(T, grid))
    return out
