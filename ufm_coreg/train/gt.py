"""The coarse GT matrix of §3.2 and the exact fine-level targets, in our pixel convention.

Coarse cells are ``p × p`` patches (p = 8). Cell (row r, column c) has token index ``r * w_c + c``
and covers the pixel centres ``8c .. 8c+7`` (x) and ``8r .. 8r+7`` (y); its centre is
``(8c + 3.5, 8r + 3.5)`` (the paper's ``i·p + p/2`` is the same point in a corner-based convention).
A continuous point (x, y) therefore lies in cell ``(floor((y + 0.5) / 8), floor((x + 0.5) / 8))`` and
inside the image when ``-0.5 <= x < w - 0.5`` and ``-0.5 <= y < h - 0.5``. The paper's
``floor((c + 1) / p)`` is the same rule for its own, 1-based, convention; ours is derived from the
pixel footprint above and checked by construction in ``tests/train/test_gt_matrix.py``.

``GT[i, j] = 1`` iff cell i of I_a is usable (valid and not masked), its centre maps through
``H_ab`` (I_a px -> I_b px) inside I_b, onto a pixel that is valid, into cell j, and cell j is usable.
Each row has at most one 1; rows and columns of masked or invalid cells are all zero.
"""
from __future__ import annotations

import numpy as np

from .geometry import apply

__all__ = ["PATCH", "cell_centres", "cell_of_points", "coarse_gt_indices", "gt_matrix", "fine_targets",
           "cell_fraction"]

PATCH = 8


def cell_centres(hw_c: tuple[int, int], patch: int = PATCH) -> np.ndarray:
    """(N, 2) centres (x, y) of the coarse cells of an image with ``hw_c`` = (h/p, w/p) cells."""
    hc, wc = hw_c
    r, c = np.divmod(np.arange(hc * wc), wc)
    off = (patch - 1) / 2.0
    return np.stack([patch * c + off, patch * r + off], axis=1).astype(np.float64)


def cell_of_points(pts: np.ndarray, hw_c: tuple[int, int], patch: int = PATCH) -> np.ndarray:
    """Token index of the cell that holds each (x, y) point, or -1 outside the image."""
    hc, wc = hw_c
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    col = np.floor((pts[:, 0] + 0.5) / patch)
    row = np.floor((pts[:, 1] + 0.5) / patch)
    ok = np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < wc) & (row >= 0) & (row < hc)
    idx = np.where(ok, row * wc + col, -1)
    return idx.astype(np.int64)


def cell_fraction(valid: np.ndarray, patch: int = PATCH) -> np.ndarray:
    """Fraction of valid pixels in each coarse cell of a bool (h, w) image, flattened (N,)."""
    h, w = valid.shape
    v = np.asarray(valid, dtype=np.float32).reshape(h // patch, patch, w // patch, patch)
    return v.mean(axis=(1, 3)).reshape(-1)


def coarse_gt_indices(
    H_ab: np.ndarray,
    shape_a: tuple[int, int],
    shape_b: tuple[int, int],
    usable_a: np.ndarray,
    usable_b: np.ndarray,
    valid_b: np.ndarray | None = None,
    patch: int = PATCH,
) -> tuple[np.ndarray, np.ndarray]:
    """For each cell i of I_a: the matching cell j of I_b, or -1; plus the true centre positions.

    ``usable_a`` / ``usable_b``: bool (N_a,) / (N_b,) — valid and not randomly masked.
    ``valid_b``: optional bool (h, w) pixel validity of I_b (the mapped centre's nearest pixel must be valid).
    Returns ``(gt_j [N_a] int64, pts_b [N_a, 2] float64)`` where ``pts_b`` is the true position in I_b of
    every cell centre of I_a (also for rows without a match).
    """
    hw_a = (shape_a[0] // patch, shape_a[1] // patch)
    hw_b = (shape_b[0] // patch, shape_b[1] // patch)
    pts_b = apply(H_ab, cell_centres(hw_a, patch))
    j = cell_of_points(pts_b, hw_b, patch)
    ok = (j >= 0) & np.asarray(usable_a, dtype=bool)
    if valid_b is not None:
        hb, wb = valid_b.shape
        xi = np.clip(np.floor(pts_b[:, 0] + 0.5), 0, wb - 1).astype(np.int64)
        yi = np.clip(np.floor(pts_b[:, 1] + 0.5), 0, hb - 1).astype(np.int64)
        ok &= np.asarray(valid_b, dtype=bool)[yi, xi]
    jj = np.where(j >= 0, j, 0)
    ok &= np.asarray(usable_b, dtype=bool)[jj]
    return np.where(ok, j, -1).astype(np.int64), pts_b


def gt_matrix(gt_j: np.ndarray, n_b: int) -> np.ndarray:
    """Dense bool (N_a, N_b) GT matrix from the per-row indices of :func:`coarse_gt_indices`."""
    gt_j = np.asarray(gt_j)
    M = np.zeros((len(gt_j), int(n_b)), dtype=bool)
    rows = np.nonzero(gt_j >= 0)[0]
    M[rows, gt_j[rows]] = True
    return M


def fine_targets(H_ab: np.ndarray, kpts_a: np.ndarray) -> np.ndarray:
    """Exact fine-level targets: the true positions in I_b of the points ``kpts_a`` of I_a."""
    return apply(H_ab, kpts_a)
