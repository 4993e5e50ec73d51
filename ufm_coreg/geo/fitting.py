"""Model fits by kind and the spatial blocks and check-point lattices the verdict's evidence draws on.

The held-out residuals (:func:`ufm_coreg.geo.quality.cross_validate`), the block bootstrap and the
check points of :func:`ufm_coreg.geo.significance.significance`, the plausibility lattice and the
per-GCP uncertainty all refit a transform kind on subsets of the GCPs, group GCPs into square cells
of the reference work grid, or evaluate a correction on a lattice over the valid overlap. Coordinates
are reference work-grid pixels.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["N_PARAMS", "fit_kind", "block_cells", "block_size", "n_params", "check_lattice"]

#: parameters of the polynomial kinds (both axes); the TPS counts its effective degrees of freedom
N_PARAMS = {"identity": 0, "shift": 2, "affine": 6, "poly2": 12, "poly3": 20}


def fit_kind(kind: str, ref: np.ndarray, mov: np.ndarray, w: np.ndarray, tps_opts: dict | None = None):
    """A transform of ``kind`` fitted to ``ref -> mov`` with weights ``w``; ``identity`` gives the zero
    shift, ``tps`` takes ``tps_opts`` (smoothing, max_points)."""
    from .transforms import ShiftTransform, fit_transform

    if kind == "identity":
        return ShiftTransform(np.zeros(2))
    if kind == "tps":
        return fit_transform("tps", ref, mov, w, **(tps_opts or {}))
    return fit_transform(kind, ref, mov, w)


def block_cells(ref_xy: np.ndarray, cell_px: float) -> np.ndarray:
    """The cell label (0..n_cells-1) of every point on a grid of square cells of ``cell_px``."""
    c = np.floor(ref_xy / cell_px).astype(np.int64)
    _, label = np.unique(c[:, 0] * (1 << 32) + c[:, 1], return_inverse=True)
    return label.reshape(-1)


def block_size(ref_xy: np.ndarray, n_blocks: int = 16, lo: float = 16.0, hi: float = 128.0) -> float:
    """The cell size of the spatial blocks: the points' largest extent / √n_blocks, within lo-hi px."""
    ext = np.ptp(ref_xy, axis=0).max() if len(ref_xy) else 1.0
    return float(np.clip(ext / math.sqrt(n_blocks), lo, hi))


def n_params(T) -> float:
    """The parameters of a fitted transform: :data:`N_PARAMS` by kind, twice the effective degrees of
    freedom for a TPS (its ``n_params`` when that is unknown)."""
    if T.kind == "tps":
        dof = getattr(T, "effective_dof", float("nan"))
        return 2.0 * dof if math.isfinite(dof) and dof > 0 else float(T.n_params)
    return float(N_PARAMS.get(T.kind, getattr(T, "n_params", 2)))


def check_lattice(valid: np.ndarray, factor: float, n: int = 21) -> np.ndarray:
    """Points of an n×n lattice over the valid overlap (work px): ``valid`` is the overlap on a coarse
    grid of ``factor`` work px per cell; every lattice point when none falls on a valid cell."""
    h, w = valid.shape
    xs = (np.linspace(0, w - 1, n) + 0.5) * factor - 0.5
    ys = (np.linspace(0, h - 1, n) + 0.5) * factor - 0.5
    gx, gy = np.meshgrid(xs, ys)
    ci = np.clip(np.floor((gx + 0.5) / factor).astype(int), 0, w - 1)
    ri = np.clip(np.floor((gy + 0.5) / factor).astype(int), 0, h - 1)
    keep = valid[ri, ci]
    pts = np.stack([gx[keep], gy[keep]], 1)
    return pts if len(pts) else np.stack([gx.ravel(), gy.ravel()], 1)
