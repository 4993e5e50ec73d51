"""Staged, reported GCP filtering: confidence, per-tile consistency, robust global check, thinning.

Every stage records how many points went in and came out, so the report shows where GCPs were lost::

    kept, info = filter_gcps(gcps, FilterConfig())
    info["stages"] == [{"name": "finite", "in": 812, "out": 812, ...}, {"name": "confidence", ...}, ...]

Stages (each can be switched off by its parameter, see :class:`FilterConfig`):

1. ``finite`` and ``confidence``: drop NaN/inf, ``confidence < min_confidence`` and
   ``sigma2 > max_sigma2``.
2. ``tile consistency``: within each tile, a robust affine fit of the tile's own displacements
   (iteratively re-weighted, trimmed at ``tile_mad_k`` robust sigmas, never tighter than
   ``tile_min_scale_px``); tiles with too few points for an affine use median + k·MAD. An affine per
   512² tile follows any smooth distortion the engine accepts, so only inconsistent points go.
3. ``global model``: one affine over all points with OpenCV's MAGSAC++ (``cv2.USAC_MAGSAC``),
   threshold ``ransac_threshold_px``. Points outside it are *re-admitted* when their displacement
   agrees within ``local_tol_px`` with the displacement predicted there by a local affine fit to
   their ``neighbours`` nearest inliers, repeatedly, so a smooth distortion larger than the threshold (a 4-px polynomial warp) survives
   while isolated or clustered gross outliers (whose neighbours disagree) do not.
4. ``neighbour consistency``: a point whose displacement deviates from the local affine
   prediction of its ``neighbours`` nearest points by more than ``local_k`` robust sigmas (floor ``local_min_px``) goes.
5. ``thinning``: a grid of ``thin_cell_px`` cells on the reference work grid keeps the
   ``max_per_cell`` best points per cell (highest ``confidence / sigma2``), which also removes the
   duplicates that overlapping tiles produce.

:func:`reject_by_model` is the final residual-based pass after a transform is fitted.
:func:`neighbour_disagreement` compares whole tiles: each tile's median displacement against the
prediction of its neighbouring tiles (the engine searches a disagreeing tile again, before these
stages run: :func:`ufm_coreg.engine.match.search_pairs`).
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from .gcps import GCPSet

log = logging.getLogger(__name__)

__all__ = ["FilterConfig", "filter_gcps", "reject_by_model", "tile_medians", "neighbour_disagreement", "region_holdout",
           "REGION_KINDS", "MotionConfig", "split_motions", "exclude_second_motion"]

_MAD = 1.4826  # MAD → sigma for a normal distribution


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of :func:`filter_gcps` (0 or None switches a stage's test off where noted).

    min_confidence: drop points below this confidence (0 keeps all).
    max_sigma2: drop points whose positional variance exceeds this (px²; 0 = no limit).
    tile_mad_k: per-tile rejection at this many robust sigmas (0 = stage off).
    tile_min_scale_px: the robust sigma used per tile is never below this (px).
    tile_min_points: tiles with fewer points are left to the global stages.
    ransac_threshold_px: MAGSAC++ inlier threshold of the global affine (px; 0 = stage off).
    local_tol_px: an outlier of the global affine is re-admitted when within this of its inlier
        neighbours' median displacement (px).
    neighbours: neighbours used by the local tests.
    local_k: neighbour-consistency rejection at this many robust sigmas (0 = stage off).
    local_min_px: the neighbour-consistency threshold is never below this (px).
    thin_cell_px: thinning grid cell (work px; 0 = no thinning).
    max_per_cell: points kept per thinning cell.
    """

    min_confidence: float = 0.2
    max_sigma2: float = 4.0
    tile_mad_k: float = 4.0
    tile_min_scale_px: float = 0.5
    tile_min_points: int = 8
    ransac_threshold_px: float = 3.0
    local_tol_px: float = 1.0
    neighbours: int = 10
    local_k: float = 4.0
    local_min_px: float = 0.75
    thin_cell_px: float = 32.0
    max_per_cell: int = 1

    def __post_init__(self):
        for name in (
            "min_confidence", "max_sigma2", "tile_mad_k", "tile_min_scale_px", "ransac_threshold_px",
            "local_tol_px", "local_k", "local_min_px", "thin_cell_px",
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"filter option {name} must be a number ≥ 0, got {v!r}")
        for name in ("tile_min_points", "neighbours", "max_per_cell"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"filter option {name} must be an integer ≥ 1, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


def _robust_scale(x: np.ndarray) -> float:
    """1.4826·MAD of a 1-D sample (0 when empty)."""
    if not len(x):
        return 0.0
    return float(_MAD * np.median(np.abs(x - np.median(x))))


def _affine_design(xy: np.ndarray) -> np.ndarray:
    c = xy.mean(0)
    s = max(float(np.abs(xy - c).max()), 1.0)
    u = (xy - c) / s
    return np.column_stack([np.ones(len(xy)), u])


def _robust_affine_inliers(ref: np.ndarray, disp: np.ndarray, k: float, min_scale: float) -> np.ndarray:
    """Inliers of an affine displacement model fitted with trimmed iterations (deterministic)."""
    n = len(ref)
    a = _affine_design(ref)
    keep = np.ones(n, bool)
    # start from the median displacement: robust to up to half outliers
    r = np.hypot(*(disp - np.median(disp, axis=0)).T)
    scale = max(_MAD * float(np.median(r)), min_scale)
    keep = r <= k * scale
    for _ in range(5):
        if keep.sum() < 4:
            break
        coef, *_ = np.linalg.lstsq(a[keep], disp[keep], rcond=None)
        r = np.hypot(*(disp - a @ coef).T)
        scale = max(_MAD * float(np.median(r[keep])), min_scale)
        new = r <= k * scale
        if np.array_equal(new, keep):
            break
        keep = new
    return keep


def _knn(xy: np.ndarray, query: np.ndarray, k: int, exclude_self: bool):
    from scipy.spatial import cKDTree

    tree = cKDTree(xy)
    kk = min(k + (1 if exclude_self else 0), len(xy))
    _, idx = tree.query(query, k=kk)
    idx = np.asarray(idx).reshape(len(query), kk)
    if exclude_self:
        idx = idx[:, 1:]
    return idx


def _local_prediction(xy_nb: np.ndarray, d_nb: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Displacement at ``xy`` (M, 2) predicted by a local affine fit to neighbours (M, K, 2).

    Falls back to the neighbours' median where the fit is degenerate (collinear neighbours).
    """
    m, k, _ = xy_nb.shape
    med = np.median(d_nb, axis=1)
    if k < 4:
        return med
    c = xy_nb.mean(axis=1, keepdims=True)
    s = np.maximum(np.abs(xy_nb - c).max(axis=(1, 2), keepdims=True), 1.0)
    u = (xy_nb - c) / s
    a = np.concatenate([np.ones((m, k, 1)), u], axis=2)  # (M, K, 3)
    ata = np.einsum("mki,mkj->mij", a, a) + 1e-9 * np.eye(3)
    atb = np.einsum("mki,mkj->mij", a, d_nb)
    cond = np.linalg.cond(ata)
    good = np.isfinite(cond) & (cond < 1e6)
    out = med.copy()
    if good.any():
        coef = np.linalg.solve(ata[good], atb[good])  # (G, 3, 2)
        q = (xy[good][:, None, :] - c[good]) / s[good]
        aq = np.concatenate([np.ones((int(good.sum()), 1, 1)), q], axis=2)  # (G, 1, 3)
        out[good] = (aq @ coef)[:, 0, :]
    return out


def _stage(stages: list, name: str, n_in: int, n_out: int, **extra) -> None:
    stages.append({"name": name, "in": int(n_in), "out": int(n_out), "n_in": int(n_in), "n_out": int(n_out), **extra})
    log.debug("filter %s: %d -> %d", name, n_in, n_out)


# --------------------------------------------------------------------------------------------------
# stages
# --------------------------------------------------------------------------------------------------


def _tile_consistency(g: GCPSet, cfg: FilterConfig) -> np.ndarray:
    keep = np.ones(len(g), bool)
    disp = g.displacement()
    for t in np.unique(g.tile_id):
        idx = np.flatnonzero(g.tile_id == t)
        if len(idx) < cfg.tile_min_points:
            continue
        if len(idx) >= max(cfg.tile_min_points, 6):
            keep[idx] = _robust_affine_inliers(g.ref_xy[idx], disp[idx], cfg.tile_mad_k, cfg.tile_min_scale_px)
        else:  # pragma: no cover - only when tile_min_points < 6
            d = disp[idx]
            dev = np.hypot(*(d - np.median(d, 0)).T)
            scale = max(_MAD * float(np.median(dev)), cfg.tile_min_scale_px)
            keep[idx] = dev <= cfg.tile_mad_k * scale
    return keep


def _global_model(g: GCPSet, cfg: FilterConfig) -> tuple[np.ndarray, dict]:
    import cv2

    n = len(g)
    src = g.ref_xy.astype(np.float32)
    dst = g.mov_xy.astype(np.float32)
    model, inl = cv2.estimateAffine2D(
        src, dst, method=cv2.USAC_MAGSAC, ransacReprojThreshold=float(cfg.ransac_threshold_px),
        maxIters=5000, confidence=0.999,
    )
    if model is None or inl is None:
        return np.ones(n, bool), {"model": None, "rescued": 0, "note": "MAGSAC found no model; stage skipped"}
    inl = inl.ravel().astype(bool)
    n_inl = int(inl.sum())
    rescued = 0
    if n_inl >= 3 and n_inl < n:
        disp = g.displacement()
        for _ in range(50):  # grow the inlier set through smooth neighbourhoods
            out_idx = np.flatnonzero(~inl)
            if not len(out_idx):
                break
            in_idx = np.flatnonzero(inl)
            nb = in_idx[_knn(g.ref_xy[in_idx], g.ref_xy[out_idx], min(cfg.neighbours, len(in_idx)), False)]
            pred = _local_prediction(g.ref_xy[nb], disp[nb], g.ref_xy[out_idx])
            ok = np.hypot(*(disp[out_idx] - pred).T) <= cfg.local_tol_px
            if not ok.any():
                break
            inl[out_idx[ok]] = True
            rescued += int(ok.sum())
    return inl, {"model": np.asarray(model).tolist(), "magsac_inliers": n_inl, "rescued": rescued}


def _neighbour_consistency(g: GCPSet, cfg: FilterConfig) -> np.ndarray:
    n = len(g)
    if n < 4:
        return np.ones(n, bool)
    disp = g.displacement()
    nb = _knn(g.ref_xy, g.ref_xy, min(cfg.neighbours, n - 1), True)
    dev = np.hypot(*(disp - _local_prediction(g.ref_xy[nb], disp[nb], g.ref_xy)).T)
    scale = _MAD * float(np.median(dev))
    thr = max(cfg.local_k * scale, cfg.local_min_px)
    return dev <= thr


def best_per_cell(xy: np.ndarray, score: np.ndarray, cell: float, k: int = 1) -> np.ndarray:
    """Boolean mask keeping, in every ``cell`` × ``cell`` square of the plane, the ``k`` points
    ``xy`` (N, 2) of highest ``score`` (ties: the earlier point, so the choice is deterministic)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    cx = np.floor(xy[:, 0] / cell).astype(np.int64)
    cy = np.floor(xy[:, 1] / cell).astype(np.int64)
    # sort by cell, then by descending score, then by original order
    order = np.lexsort((np.arange(n), -np.asarray(score, dtype=np.float64), cx, cy))
    key = np.stack([cy[order], cx[order]], 1)
    new_cell = np.ones(n, bool)
    new_cell[1:] = (key[1:] != key[:-1]).any(1)
    start = np.maximum.accumulate(np.where(new_cell, np.arange(n), 0))
    keep = np.zeros(n, bool)
    keep[order[np.arange(n) - start < k]] = True
    return keep


def _thin(g: GCPSet, cfg: FilterConfig) -> np.ndarray:
    score = g.confidence / np.maximum(g.sigma2, 1e-6)
    return best_per_cell(g.ref_xy, score, float(cfg.thin_cell_px), cfg.max_per_cell)


# --------------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------------


def filter_gcps(gcps: GCPSet, config: FilterConfig | None = None) -> tuple[GCPSet, dict]:
    """Run the stages of the module docstring; returns ``(kept, info)``.

    info = ``{"stages": [{"name", "in", "out", ...}, ...], "config": {...}, "n_in", "n_out"}``
    (``n_in``/``n_out`` are repeated in every stage for the report).
    """
    cfg = config if config is not None else FilterConfig()
    if isinstance(cfg, dict):
        cfg = FilterConfig(**cfg)
    stages: list[dict] = []
    g = gcps
    n0 = len(g)

    ok = np.isfinite(g.ref_xy).all(1) & np.isfinite(g.mov_xy).all(1) & np.isfinite(g.confidence)
    ok &= np.isfinite(g.sigma2)
    _stage(stages, "finite", len(g), int(ok.sum()))
    g = g.subset(ok)

    ok = g.confidence >= cfg.min_confidence
    if cfg.max_sigma2 > 0:
        ok &= g.sigma2 <= cfg.max_sigma2
    _stage(stages, "confidence", len(g), int(ok.sum()), min_confidence=cfg.min_confidence, max_sigma2=cfg.max_sigma2)
    g = g.subset(ok)

    if cfg.tile_mad_k > 0 and len(g):
        ok = _tile_consistency(g, cfg)
        _stage(stages, "tile consistency", len(g), int(ok.sum()), k=cfg.tile_mad_k)
        g = g.subset(ok)

    if cfg.ransac_threshold_px > 0 and len(g) >= 6:
        ok, extra = _global_model(g, cfg)
        _stage(stages, "global model", len(g), int(ok.sum()), threshold_px=cfg.ransac_threshold_px, **extra)
        g = g.subset(ok)

    if cfg.local_k > 0 and len(g) >= 4:
        ok = _neighbour_consistency(g, cfg)
        _stage(stages, "neighbour consistency", len(g), int(ok.sum()), k=cfg.local_k)
        g = g.subset(ok)

    if cfg.thin_cell_px > 0 and len(g):
        ok = _thin(g, cfg)
        _stage(stages, "thinning", len(g), int(ok.sum()), cell_px=cfg.thin_cell_px, max_per_cell=cfg.max_per_cell)
        g = g.subset(ok)

    log.info("GCP filtering: %d -> %d (%s)", n0, len(g), ", ".join(f"{s['name']} {s['out']}" for s in stages))
    return g, {"stages": stages, "config": cfg.to_dict(), "n_in": n0, "n_out": len(g)}


#: the nearest tiles whose displacements predict a tile's (:func:`neighbour_disagreement`)
TILE_NEIGHBOURS = 8
#: a tile is tested only when at least this many other tiles have a displacement of their own (five:
#: an affine takes three, and one of them may disagree with the other four)
MIN_TILE_NEIGHBOURS = 5
#: a tile disagrees with its neighbours when its median displacement lies farther from their
#: prediction than this many robust sigmas (the spread of every tile's deviation, with the tile's
#: own standard error added in quadrature; the per-tile stage's ``tile_mad_k``) ...
TILE_DISAGREEMENT_K = 4.0
#: ... and farther than this (px): the global-model stage's MAGSAC threshold (``ransac_threshold_px``),
#: beyond which a tile's matches are outliers of any smooth model through its neighbours
TILE_DISAGREEMENT_MIN_PX = 3.0


def tile_medians(gcps: GCPSet, config: FilterConfig | None = None) -> dict:
    """Each tile's displacement, from its GCPs that pass the ``finite`` and ``confidence`` stages
    (tiles with at least ``tile_min_points`` of them): ``{tile_id: {"centre": (2,), "median": (2,),
    "se": standard error of the median (px), "n"}}``, in work-grid pixels."""
    cfg = config if config is not None else FilterConfig()
    ok = np.isfinite(gcps.ref_xy).all(1) & np.isfinite(gcps.mov_xy).all(1) & np.isfinite(gcps.confidence)
    ok &= np.isfinite(gcps.sigma2) & (gcps.confidence >= cfg.min_confidence)
    if cfg.max_sigma2 > 0:
        ok &= gcps.sigma2 <= cfg.max_sigma2
    g = gcps.subset(ok)
    disp = g.displacement()
    out = {}
    for t in np.unique(g.tile_id):
        idx = np.flatnonzero(g.tile_id == t)
        if len(idx) < cfg.tile_min_points:
            continue
        med = np.median(disp[idx], axis=0)
        spread = _MAD * float(np.median(np.hypot(*(disp[idx] - med).T)))
        # the median's standard error: sqrt(pi / 2) times the mean's
        out[int(t)] = {"centre": g.ref_xy[idx].mean(0), "median": med,
                       "se": 1.2533 * spread / np.sqrt(len(idx)), "n": int(len(idx))}
    return out


def _consensus_affine(xy: np.ndarray, d: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The displacement at ``at`` of an affine through displacements ``d`` at ``xy`` (K, 2) that the
    ones disagreeing with the rest do not move: of the affines through three of them, the one of
    least truncated squared residual (MSAC, truncated at ``TILE_DISAGREEMENT_MIN_PX``), refitted by
    least squares to those within ``TILE_DISAGREEMENT_MIN_PX`` of it; their median when no three
    span a triangle."""
    from itertools import combinations

    c = xy.mean(0)
    s = max(float(np.abs(xy - c).max()), 1.0)
    a = np.column_stack([np.ones(len(xy)), (xy - c) / s])
    tri = np.array(list(combinations(range(len(xy)), 3)))
    tri = tri[np.abs(np.linalg.det(a[tri])) > 0.05]  # a triangle, not three tiles in a row
    if not len(tri):
        return np.median(d, axis=0)
    coef = np.linalg.solve(a[tri], d[tri])  # (T, 3, 2)
    res = np.hypot(*np.moveaxis(np.einsum("ki,tij->tkj", a, coef) - d, 2, 0))  # (T, K)
    thr = TILE_DISAGREEMENT_MIN_PX
    best = int(np.argmin(np.minimum(res, thr) ** 2 @ np.ones(len(xy))))
    keep = res[best] <= thr
    fit = coef[best]
    if keep.sum() > 3:
        fit, *_ = np.linalg.lstsq(a[keep], d[keep], rcond=None)
    return np.concatenate([[1.0], (at - c) / s]) @ fit


def neighbour_disagreement(gcps: GCPSet, config: FilterConfig | None = None) -> dict:
    """Tiles whose displacement disagrees with their neighbours' (the tile-level counterpart of the
    ``neighbour consistency`` stage).

    Each tile's median displacement (:func:`tile_medians`) is predicted from its
    :data:`TILE_NEIGHBOURS` nearest tiles, when at least :data:`MIN_TILE_NEIGHBOURS` others exist,
    by an affine through them (it follows a scale or rotation between the rasters from tile to tile)
    that neighbours which disagree themselves do not move (:func:`_consensus_affine`). A tile disagrees
    when its deviation exceeds ``max(TILE_DISAGREEMENT_K · sqrt(sigma² + se²),
    TILE_DISAGREEMENT_MIN_PX)``, sigma being 1.4826 × the median deviation of all tiles and se the
    tile's own standard error.

    Returns ``{"n_tested", "sigma_px", "tiles": {tile_id: {"median_px", "prediction_px",
    "deviation_px", "limit_px", "n"}}, "disagreeing": [tile ids, the largest deviation relative to
    its limit first]}``.
    """
    cfg = config if config is not None else FilterConfig()
    med = tile_medians(gcps, cfg)
    ids = sorted(med)
    out = {"n_tested": 0, "sigma_px": None, "tiles": {}, "disagreeing": []}
    if len(ids) < MIN_TILE_NEIGHBOURS + 1:
        return out
    xy = np.array([med[t]["centre"] for t in ids])
    d = np.array([med[t]["median"] for t in ids])
    nb = _knn(xy, xy, min(TILE_NEIGHBOURS, len(ids) - 1), True)
    pred = np.array([_consensus_affine(xy[j], d[j], xy[i]) for i, j in enumerate(nb)])
    dev = np.hypot(*(d - pred).T)
    sigma = _MAD * float(np.median(dev))
    rows = {}
    for i, t in enumerate(ids):
        limit = max(TILE_DISAGREEMENT_K * float(np.hypot(sigma, med[t]["se"])), TILE_DISAGREEMENT_MIN_PX)
        rows[t] = {"median_px": [float(v) for v in d[i]], "prediction_px": [float(v) for v in pred[i]],
                   "deviation_px": float(dev[i]), "limit_px": limit, "n": med[t]["n"]}
    out.update(n_tested=len(ids), sigma_px=sigma, tiles=rows,
               disagreeing=sorted((t for t in ids if rows[t]["deviation_px"] > rows[t]["limit_px"]),
                                  key=lambda t: -rows[t]["deviation_px"] / rows[t]["limit_px"]))
    return out


def reject_by_model(T, gcps: GCPSet, k: float = 3.0, min_px: float = 0.1) -> tuple[GCPSet, dict]:
    """Drop GCPs whose residual ``|T(ref_xy) - mov_xy|`` exceeds ``k`` robust sigmas.

    sigma = 1.4826 × the median absolute residual component (x and y pooled, robust to outliers);
    a point goes when its radial residual exceeds ``max(k·√2·sigma, min_px)`` (for Gaussian errors
    k = 3 removes ~1e-4 of good points). Returns ``(kept, info)`` with info = ``{"name", "in", "out",
    "threshold_px", "sigma_px"}``.
    """
    n = len(gcps)
    if n == 0:
        return gcps, {"name": "model rejection", "in": 0, "out": 0, "threshold_px": None, "sigma_px": None}
    res = T(gcps.ref_xy) - gcps.mov_xy
    comp = np.abs(res).ravel()
    sigma = _MAD * float(np.median(comp))
    thr = max(k * np.sqrt(2.0) * sigma, min_px)
    keep = np.hypot(res[:, 0], res[:, 1]) <= thr
    return gcps.subset(keep), {
        "name": "model rejection", "in": n, "out": int(keep.sum()), "threshold_px": float(thr), "sigma_px": sigma,
    }


#: the transform kinds a region hold-out must confirm before ``--transform auto`` keeps them
REGION_KINDS = ("poly3", "tps")


def region_holdout(kinds, ref_xy: np.ndarray, mov_xy: np.ndarray, weights: np.ndarray, buffer_px: float = 0.0,
                   blocks: int = 2) -> dict:
    """Held-out RMSE of each kind in ``kinds`` when whole regions of the scene are left out.

    The GCPs' extent is cut into ``blocks`` × ``blocks`` regions at the quantiles of their
    positions (each holds about as many GCPs); every region is predicted by a fit on the GCPs outside
    it, farther than ``buffer_px`` from it (its neighbours share template pixels with it). The
    h-block cross-validation of :func:`ufm_coreg.geo.transforms.select_transform` leaves out one
    neighbourhood at a time, which a flexible model bridges by interpolating its neighbours; a region
    is a different part of the scene, so a model only passes this when it holds where it was not fitted.
    Returns kind -> RMS radial error (px) over every predicted GCP, or None when a region cannot be
    fitted (too few GCPs outside it)."""
    from ..errors import TooFewGCPsError
    from .transforms import MIN_POINTS, fit_transform

    ref = np.asarray(ref_xy, np.float64)
    mov = np.asarray(mov_xy, np.float64)
    w = np.asarray(weights, np.float64)
    qs = np.linspace(0, 1, blocks + 1)
    ex = np.quantile(ref[:, 0], qs)
    ey = np.quantile(ref[:, 1], qs)
    ex[-1] += 1e-6
    ey[-1] += 1e-6
    out = {}
    for kind in kinds:
        err = []
        ok = True
        for i in range(blocks):
            for j in range(blocks):
                x0, x1, y0, y1 = ex[i], ex[i + 1], ey[j], ey[j + 1]
                held = (ref[:, 0] >= x0) & (ref[:, 0] < x1) & (ref[:, 1] >= y0) & (ref[:, 1] < y1)
                dx = np.maximum(np.maximum(x0 - ref[:, 0], ref[:, 0] - x1), 0.0)
                dy = np.maximum(np.maximum(y0 - ref[:, 1], ref[:, 1] - y1), 0.0)
                train = np.hypot(dx, dy) > buffer_px
                if not held.any():
                    continue
                if train.sum() < max(MIN_POINTS.get(kind, 3), 3 * 6):
                    ok = False
                    break
                try:
                    T = fit_transform(kind, ref[train], mov[train], w[train])
                except (TooFewGCPsError, np.linalg.LinAlgError, ValueError):
                    ok = False
                    break
                err.append(T(ref[held]) - mov[held])
            if not ok:
                break
        out[kind] = float(np.sqrt((np.vstack(err) ** 2).sum(1).mean())) if ok and err else None
    return out


# --------------------------------------------------------------------------------------------------
# a second motion (clouds against the ground, parallax of tall objects)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionConfig:
    """Parameters of :func:`split_motions`.

    min_share: the second group holds at least this share of the GCPs' weight (and of their count).
    min_points: ... and at least this many GCPs.
    min_offset_px: its offset from the ground's field is at least this (px) ...
    offset_sigmas: ... and at least this many times the two groups' residual scale.
    max_gain: two motions explain the GCPs only when their residual scale (RMS per axis over the
        GCPs the two models explain) is at most this share of one cubic polynomial field's over the
        same GCPs (a gradual distortion is one field, which the cubic fits).
    """

    min_share: float = 0.10
    min_points: int = 8
    min_offset_px: float = 0.3
    offset_sigmas: float = 4.0
    max_gain: float = 0.6

    def __post_init__(self):
        for name in ("min_share", "min_offset_px", "offset_sigmas", "max_gain"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"motion option {name} must be a number ≥ 0, got {v!r}")
        if not isinstance(self.min_points, (int, np.integer)) or self.min_points < 1:
            raise ConfigError(f"motion option min_points must be an integer ≥ 1, got {self.min_points!r}")


def _poly_design(xy: np.ndarray, order: int, centre: np.ndarray, scale: float) -> np.ndarray:
    u = (xy - centre) / scale
    cols = [np.ones(len(u))]
    for n in range(1, order + 1):
        for i in range(n + 1):
            cols.append(u[:, 0] ** (n - i) * u[:, 1] ** i)
    return np.column_stack(cols)


def _robust_field(xy: np.ndarray, d: np.ndarray, w: np.ndarray, order: int, use: np.ndarray | None = None):
    """A weighted polynomial displacement field of ``order`` fitted to ``use`` (trimmed at 3 robust
    sigmas, three passes): a function of positions (M, 2) -> (M, 2)."""
    c, s = xy.mean(0), max(float(np.abs(xy - xy.mean(0)).max()), 1.0)
    a = _poly_design(xy, order, c, s)
    keep = np.ones(len(xy), bool) if use is None else use.copy()
    sw = np.sqrt(np.maximum(w, 0.0))[:, None]
    coef = np.zeros((a.shape[1], 2))
    for _ in range(3):
        if keep.sum() < a.shape[1]:
            break
        coef, *_ = np.linalg.lstsq(a[keep] * sw[keep], d[keep] * sw[keep], rcond=None)
        r = np.abs(d - a @ coef).ravel()
        scale = _robust_scale(r.reshape(-1, 2)[keep].ravel())
        new = (np.abs(d - a @ coef).max(1) <= max(3.0 * scale, 1e-6))
        new = new if use is None else (new & use)
        if np.array_equal(new, keep):
            break
        keep = new
    return lambda q: _poly_design(np.asarray(q, np.float64).reshape(-1, 2), order, c, s) @ coef


def _hull_area(xy: np.ndarray) -> float:
    if len(xy) < 3:
        return 0.0
    import cv2

    return float(cv2.contourArea(cv2.convexHull(xy.astype(np.float32))))


def _wmedian(x: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(x)
    cw = np.cumsum(w[o])
    return float(x[o][np.searchsorted(cw, 0.5 * cw[-1])])


def _motion_starts(xy, d, w, cfg) -> list:
    """Starting groups of :func:`_alternate`: the outliers of a robust affine field, their complement
    (when the second motion holds most GCPs the affine follows it), and a two-means split of the
    affine residuals."""
    r = d - _robust_field(xy, d, w, 1)(xy)
    sA = _robust_scale(r.ravel())
    out = np.abs(r).max(1) > max(3.0 * sA, 0.5 * cfg.min_offset_px)
    starts = [out, ~out]
    c = np.array([np.median(r[~out], 0), np.median(r[out], 0)]) if out.any() and (~out).any() else None
    if c is not None:
        for _ in range(10):
            lab = np.hypot(*(r - c[1]).T) < np.hypot(*(r - c[0]).T)
            if lab.all() or not lab.any():
                break
            c = np.array([r[~lab].mean(0), r[lab].mean(0)])
        starts.append(lab)
    return starts


def _alternate(xy, d, w, second, cfg):
    """Alternating assignment from the group ``second``: ``(second, r, offset, cost)`` or None when a
    group runs out of GCPs; ``r`` = residual to the ground's quadratic field, ``cost`` = the mean
    residual (capped at 3 px) of each GCP under its own model."""
    for _ in range(10):
        if second.sum() < cfg.min_points or (~second).sum() < cfg.min_points:
            return None
        r = d - _robust_field(xy, d, w, 2, use=~second)(xy)
        off = np.array([_wmedian(r[second, 0], w[second]), _wmedian(r[second, 1], w[second])])
        new = np.hypot(*(r - off).T) < np.hypot(*r.T)
        if np.array_equal(new, second):
            break
        second = new
    res = np.hypot(*np.where(second[:, None], r - off, r).T)
    return second, r, off, float(np.minimum(res, 3.0).mean())


def split_motions(ref_xy: np.ndarray, disp: np.ndarray, weights: np.ndarray,
                  config: MotionConfig | None = None) -> tuple[np.ndarray, dict]:
    """Whether GCPs split into two groups that move differently, and which group is the ground.

    ref_xy, disp: (N, 2) reference positions and displacements (moving − reference, px); weights (N,).
    Model: the ground moves by a smooth field (a quadratic polynomial in the position: a shift,
    affine or gradual distortion of the pair), the second group by the same field plus a constant
    offset (a cloud layer seen from another angle, the parallax of tall objects). The groups are
    found by alternating assignment (each GCP to the model that predicts it better) from the
    outliers of one robust affine field. They count as two motions only when the second holds
    ``min_share`` of the weight and ``min_points`` GCPs, its offset exceeds ``min_offset_px`` and
    ``offset_sigmas`` residual scales, and the two models leave at most ``max_gain`` of the residual
    scale of one cubic field (a gradual distortion is one field: the cubic fits it, and splitting
    it gains nothing). The ground is the group with the larger product of weight and spread (the
    area of its convex hull): clouds and tall objects are local, the terrain is everywhere.

    Returns ``(keep, entry)``: keep (N,) bool, True for the ground (all True when no second motion
    is found); entry = ``{"name": "second motion", "found", "in", "out", "n_in", "n_out", ...}`` (a
    stage of the report's GCP stages) with, when found,
    ``n_excluded``, ``share`` (of the weight), ``offset_px`` ([dx, dy] of the excluded group against
    the ground's field), ``offset_norm_px``, ``area_fraction`` (its hull against all GCPs' hull),
    ``bbox`` ([x0, y0, x1, y1] reference px) and ``sigma_px`` (residual scale of the two groups
    against one field's).
    """
    cfg = config if config is not None else MotionConfig()
    xy = np.asarray(ref_xy, np.float64).reshape(-1, 2)
    d = np.asarray(disp, np.float64).reshape(-1, 2)
    w = np.asarray(weights, np.float64).ravel()
    n = len(xy)
    keep = np.ones(n, bool)
    entry = {"name": "second motion", "found": False, "in": n, "out": n, "n_in": n, "n_out": n}
    if n < 2 * max(cfg.min_points, 10):
        return keep, {**entry, "note": "too few GCPs to look for a second motion"}
    one = _robust_field(xy, d, w, 3)
    best = None
    for start in _motion_starts(xy, d, w, cfg):
        fit = _alternate(xy, d, w, start, cfg)
        if fit is not None and (best is None or fit[3] < best[3]):
            best = fit
    if best is None:
        return keep, {**entry, "note": "no second group of GCPs"}
    second, r, off, _ = best
    res = np.hypot(*np.where(second[:, None], r - off, r).T)
    # both models judged on the GCPs the two explain (gross outliers of either left out)
    explained = res <= max(3.0 * _MAD * float(np.median(res)), 0.1)
    sigma2 = float(np.sqrt((res[explained] ** 2).mean() / 2.0))
    sigma1 = float(np.sqrt((((d - one(xy))[explained]) ** 2).mean() / 2.0))
    share = float(w[second].sum() / max(w.sum(), 1e-12))
    norm = float(np.hypot(*off))
    found = (min(share, 1 - share) >= cfg.min_share and min(second.sum(), (~second).sum()) >= cfg.min_points
             and norm >= max(cfg.min_offset_px, cfg.offset_sigmas * sigma2) and sigma2 <= cfg.max_gain * sigma1)
    stats = {"sigma_two_motions_px": round(sigma2, 4), "sigma_one_field_px": round(sigma1, 4),
             "candidate_offset_px": round(norm, 4)}
    if not found:
        return keep, {**entry, **stats}
    total = max(_hull_area(xy), 1e-9)
    score = {g: float(w[m].sum()) * _hull_area(xy[m]) for g, m in (("a", ~second), ("b", second))}
    excluded = second if score["a"] >= score["b"] else ~second
    sign = 1.0 if excluded is second else -1.0
    keep = ~excluded
    ex = xy[excluded]
    entry.update(found=True, out=int(keep.sum()), n_out=int(keep.sum()), n_excluded=int(excluded.sum()),
                 share=round(float(w[excluded].sum() / max(w.sum(), 1e-12)), 4),
                 offset_px=[round(sign * float(v), 4) for v in off], offset_norm_px=round(norm, 4),
                 area_fraction=round(_hull_area(ex) / total, 4),
                 bbox=[float(ex[:, 0].min()), float(ex[:, 1].min()), float(ex[:, 0].max()), float(ex[:, 1].max())],
                 **stats)
    log.info("a second motion was found and excluded: %d GCPs (%.0f %% of the weight) moving (%.2f, %.2f) px "
             "against the ground", entry["n_excluded"], 100 * entry["share"], *entry["offset_px"])
    return keep, entry


def exclude_second_motion(gcps: GCPSet, config: MotionConfig | None = None) -> tuple[GCPSet, dict]:
    """:func:`split_motions` on a :class:`GCPSet` (its weights, :meth:`GCPSet.weights`): the ground
    GCPs and the report entry."""
    if not len(gcps):
        return gcps, {"name": "second motion", "found": False, "in": 0, "out": 0, "n_in": 0, "n_out": 0}
    keep, entry = split_motions(gcps.ref_xy, gcps.displacement(), gcps.weights(), config)
    return (gcps.subset(keep) if entry["found"] else gcps), entry
