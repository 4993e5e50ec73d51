"""Closed-form spatial cross-validation of linear least-squares smoothers (used by geo.transforms).

Every transform the engine fits (shift, polynomials, a thin-plate spline with a fixed set of
kernel centres) is a weighted, possibly penalised, linear least-squares smoother ``ŷ = H y``. For
such a smoother the fit *without* a set D of points predicts D exactly as
``y_D - f⁻ᴰ(x_D) = (I - H_DD)⁻¹ (y_D - ŷ_D)`` (the leave-out lemma, for blocks), so held-out
residuals of every point need one fit and one small solve per point, never a refit.

The held-out sets are neighbourhoods (h-block cross-validation): each GCP is predicted without the
GCPs within a buffer of it, because neighbouring matches share image content and their errors are
correlated; predicting a point from its near-duplicates rewards fitting that noise.

Coordinates are reference work-grid pixels; displacements ``y`` are (N, 2) ``mov - ref``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["Smoother", "BlockCV", "Neighbourhoods", "held_out", "cv_buffer_px", "cv_rmse", "CV_BUFFER_SPACINGS"]

#: the spatial-CV buffer in mean GCP spacings (see :func:`cv_buffer_px`)
CV_BUFFER_SPACINGS = 1.5


class Smoother:
    """``minimise Σ w_i |y_i - (Xβ)_i|² + λ βᵀΩβ`` for every λ at once (Demmler-Reinsch basis).

    x: (N, P) design; w: (N,) weights; y: (N, 2) displacements; omega: (P, P) penalty or None.
    With √W X = U S Vᵀ (rank r) and S⁻¹ Vᵀ Ω V S⁻¹ = Q diag(e) Qᵀ, the orthonormal basis Z = U Q
    gives √W ŷ = Z diag(g) Zᵀ √W y with g = 1 / (1 + λ e), the hat matrix's trace Σ g (effective
    degrees of freedom per axis) and β = V S⁻¹ Q diag(g) Zᵀ √W y. Polynomials have Ω = 0 (g = 1).
    ``null``: the columns of ``x`` that are never penalised (for the block check of :class:`BlockCV`).
    """

    def __init__(self, x, w, y, omega=None, null=None):
        self.sw = np.sqrt(w)
        a = x * self.sw[:, None]
        if len(a) >= 2 * a.shape[1]:
            # tall: the Gram matrix (P × P) is much cheaper than an SVD of A and, for these
            # designs (condition ≤ ~1e6 when N ≥ 2P), accurate enough
            s2, v = np.linalg.eigh(a.T @ a)
            s2, v = s2[::-1], v[:, ::-1]
            keep = s2 > max(float(s2[0]), 1e-300) * 1e-13 if len(s2) else np.zeros(0, bool)
            s, vt = np.sqrt(s2[keep]), v[:, keep].T
            u = (a @ vt.T) / s
        else:
            u, s, vt = np.linalg.svd(a, full_matrices=False)
            r = int((s > s[0] * 1e-10).sum()) if len(s) and s[0] > 0 else 0
            u, s, vt = u[:, :r], s[:r], vt[:r]
        self.full_rank = len(s) == x.shape[1]
        if omega is None:
            e, q = np.zeros(len(s)), np.eye(len(s))
        else:
            c = (vt @ omega @ vt.T) / np.outer(s, s)
            e, q = np.linalg.eigh(0.5 * (c + c.T))
            e = np.maximum(e, 0.0)
        self.e = e
        self.z = u @ q
        self.coef_map = vt.T @ (q / s[:, None])
        self.swy = y * self.sw[:, None]
        self.zy = self.z.T @ self.swy
        cols = x if null is None else x[:, null]
        self.z_null = np.linalg.qr(cols * self.sw[:, None])[0]

    def g(self, lam: float) -> np.ndarray:
        return 1.0 / (1.0 + lam * self.e)

    def dof(self, lam: float) -> float:
        return float(self.g(lam).sum())

    def coef(self, lam: float) -> np.ndarray:
        return self.coef_map @ (self.g(lam)[:, None] * self.zy)


class BlockCV:
    """Held-out residuals of a :class:`Smoother` for the held-out sets ``sel`` of a :class:`Neighbourhoods`.

    For a penalised least-squares smoother the fit without a set D predicts D with
    ``y_D - f⁻ᴰ(x_D) = (I - H_DD)⁻¹ (y_D - ŷ_D)`` (the leave-out lemma, for blocks): exact, one fit.
    A block is not scored when the points outside it cannot determine the unpenalised part.
    """

    def __init__(self, sm: Smoother, blocks: "Neighbourhoods", sel=None):
        idx, valid, held = blocks.idx, blocks.valid, blocks.held
        if sel is not None:
            idx, valid, held = idx[sel], valid[sel], held[sel]
            width = max(int(valid.sum(axis=1).max(initial=1)), 1)
            idx, valid, held = idx[:, :width], valid[:, :width], held[:, :width]
        self.sm, self.idx, self.valid = sm, idx, valid
        self.zd = sm.z[idx] * valid[..., None]  # (B, M, r)
        zn = sm.z_null[idx] * valid[..., None]  # (B, M, p0)
        p0 = zn.shape[-1]
        ok = np.linalg.eigvalsh(np.eye(p0)[None] - np.matmul(np.swapaxes(zn, 1, 2), zn)).min(axis=1) > 1e-8
        self.use = held & ok[:, None]

    def residuals(self, lam: float) -> np.ndarray:
        """(N, 2) ``fit - y`` of every scored point from outside its neighbourhood; NaN: not scored."""
        sm = self.sm
        g = sm.g(lam)
        et = sm.swy - sm.z @ (g[:, None] * sm.zy)  # √W (y - ŷ)
        m = self.idx.shape[1]
        a = np.eye(m)[None] - np.matmul(self.zd * g, np.swapaxes(self.zd, 1, 2))
        bad = ~self.use.any(axis=1)
        a[bad] = np.eye(m)
        try:
            sol = np.linalg.solve(a, et[self.idx] * self.valid[..., None])
        except np.linalg.LinAlgError:  # a numerically singular block: solve one by one
            sol = np.stack([np.linalg.lstsq(ai, bi, rcond=None)[0]
                            for ai, bi in zip(a, et[self.idx] * self.valid[..., None])])
        out = np.full((len(sm.sw), 2), np.nan)
        out[self.idx[self.use]] = -sol[self.use] / sm.sw[self.idx[self.use]][:, None]
        return out


def held_out(sm: Smoother, blocks: "Neighbourhoods", lam: float, chunk: int = 256) -> np.ndarray:
    """(N, 2) held-out residuals of every point, in chunks of neighbourhoods of similar size (bounded
    memory); NaN where a point cannot be predicted."""
    out = np.full((len(sm.sw), 2), np.nan)
    order = np.argsort(blocks.valid.sum(axis=1), kind="stable")
    for i in range(0, len(order), chunk):
        part = BlockCV(sm, blocks, order[i: i + chunk]).residuals(lam)
        ok = np.isfinite(part).all(axis=1)
        out[ok] = part[ok]
    return out


class Neighbourhoods:
    """Held-out sets of the spatial CV (h-block leave-one-out): each point is predicted by a fit
    without the points within ``buffer`` (Euclidean, reference px) of it, itself included.

    idx (N, M) point indices of each left-out set (padded), valid (N, M) real entries, held (N, M)
    the predicted point.
    """

    def __init__(self, ref_px: np.ndarray, buffer: float):
        from scipy.spatial import cKDTree

        self.buffer = float(buffer)
        n = len(ref_px)
        near = cKDTree(ref_px).query_ball_point(ref_px, self.buffer)
        width = max(len(r) for r in near)
        self.idx = np.zeros((n, width), np.int64)
        self.valid = np.zeros((n, width), bool)
        for i, r in enumerate(near):
            self.idx[i, : len(r)] = r
            self.valid[i, : len(r)] = True
        self.held = self.valid & (self.idx == np.arange(n)[:, None])

    def __len__(self) -> int:
        return len(self.idx)


def cv_buffer_px(ref_xy: np.ndarray, min_px: float = 0.0) -> float:
    """Default spatial-CV buffer (px): ``CV_BUFFER_SPACINGS`` mean GCP spacings ``√(area / N)``, or
    ``min_px`` when larger (the matcher's support: the side of its correlation patches or templates),
    at most a fifth of the extent. Neighbouring matches share image content (overlapping correlation
    patches, the same feature seen by overlapping tiles), so their errors are correlated over the
    larger of their spacing and their support; held-out points closer than that to a training point
    would reward fitting the noise."""
    ref = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    n = max(len(ref), 1)
    ext = np.ptp(ref, axis=0) if len(ref) else np.ones(2)
    area = max(float(ext[0]), 1.0) * max(float(ext[1]), 1.0)
    want = max(CV_BUFFER_SPACINGS * np.sqrt(area / n), float(min_px or 0.0))
    return float(max(1.0, min(want, max(float(ext.max()), 1.0) / 5.0)))


def cv_rmse(res: np.ndarray) -> tuple[float, int]:
    """RMS radial error of the scored (finite) rows of (N, 2) held-out residuals, and their count."""
    ok = np.isfinite(res).all(axis=1)
    if not ok.any():
        return float("nan"), 0
    return float(np.sqrt((res[ok] ** 2).sum(1).mean())), int(ok.sum())
