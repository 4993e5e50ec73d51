"""Geometric transforms between the reference and the moving work grid, their fit and their choice.

Direction (DESIGN.md): a transform ``T`` maps **reference work-grid pixels to moving work-grid
pixels**, ``T(ref_xy) ≈ mov_xy``; warping samples the moving image at ``T(p)`` for every output pixel
``p``. Pixels are ``x`` = column, ``y`` = row, 0-based pixel centres.

Kinds:

- ``shift``   ``T(p) = p + d`` (2 parameters).
- ``affine``  ``T(p) = p + a0 + a1 u + a2 v`` per axis (6 parameters).
- ``poly2``   full 2nd-order polynomial displacement per axis (12 parameters).
- ``poly3``   full 3rd-order polynomial displacement per axis (20 parameters).
- ``tps``     thin-plate spline displacement with an affine part and a smoothing parameter
  chosen by generalised cross-validation (GCV) unless given.

Polynomials and the TPS work in *normalised* coordinates ``u = (x - cx) / s``, ``v = (y - cy) / s``
(centre and half-extent of the fitting points' bounding box) so the normal equations stay well
conditioned; ``to_dict`` stores those constants so a saved solution re-applies exactly.

Fits are weighted least squares: ``minimise Σ w_i |T(ref_i) - mov_i|²``; pass ``weights`` =
``confidence / sigma2`` (:meth:`ufm_coreg.geo.gcps.GCPSet.weights`) for the usual inverse-variance
weighting.
"""
from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from ..errors import ConfigError, TooFewGCPsError

log = logging.getLogger(__name__)

__all__ = [
    "KINDS",
    "MIN_POINTS",
    "Transform",
    "ShiftTransform",
    "PolyTransform",
    "TPSTransform",
    "fit_transform",
    "select_transform",
    "residuals",
    "rmse",
    "ce90",
    "invert_points",
]

KINDS = ("shift", "affine", "poly2", "poly3", "tps")
_DEGREE = {"affine": 1, "poly2": 2, "poly3": 3}
#: the fewest points each kind can be fitted to (select_transform asks for 3× the parameters)
MIN_POINTS = {"shift": 1, "affine": 3, "poly2": 6, "poly3": 10, "tps": 3}
#: parameters per kind (TPS: the affine part; its kernel adds 2 per point, see ``effective_dof``)
N_PARAMS = {"shift": 2, "affine": 6, "poly2": 12, "poly3": 20, "tps": 6}


# --------------------------------------------------------------------------------------------------
# Transform classes
# --------------------------------------------------------------------------------------------------


class Transform:
    """Base class: ``T(xy)`` maps (N, 2) reference work pixels to (N, 2) moving work pixels."""

    kind: str = ""
    n_params: int = 0

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        shape = xy.shape
        out = self._apply(xy.reshape(-1, 2))
        return out.reshape(shape)

    def displacement(self, xy: np.ndarray) -> np.ndarray:
        """``T(xy) - xy``, (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        return self(xy) - xy

    def _apply(self, xy: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_dict(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    @staticmethod
    def from_dict(d: dict) -> "Transform":
        """Rebuild any kind from :meth:`to_dict` output."""
        kind = d.get("kind")
        if kind == "shift":
            return ShiftTransform(np.asarray(d["shift"], dtype=np.float64))
        if kind in _DEGREE:
            return PolyTransform(
                kind,
                np.asarray(d["coef"], dtype=np.float64),
                np.asarray(d["centre"], dtype=np.float64),
                float(d["scale"]),
            )
        if kind == "tps":
            return TPSTransform(
                np.asarray(d["centres"], dtype=np.float64).reshape(-1, 2),
                np.asarray(d["kernel_coef"], dtype=np.float64).reshape(-1, 2),
                np.asarray(d["affine_coef"], dtype=np.float64).reshape(3, 2),
                np.asarray(d["centre"], dtype=np.float64),
                float(d["scale"]),
                float(d.get("smoothing", 0.0)),
                float(d.get("effective_dof", 0.0)),
            )
        raise ConfigError(
            f"unknown transform kind {kind!r} in the saved solution; use one of {', '.join(KINDS)}"
        )

    def __repr__(self) -> str:
        return f"<{type(self).__name__} kind={self.kind} n_params={self.n_params}>"


class ShiftTransform(Transform):
    """``T(p) = p + shift``; ``shift`` = (dx, dy) in work pixels."""

    kind = "shift"
    n_params = 2

    def __init__(self, shift: np.ndarray):
        self.shift = np.asarray(shift, dtype=np.float64).reshape(2)

    def _apply(self, xy):
        return xy + self.shift

    def matrix(self) -> np.ndarray:
        """2×3 matrix ``M`` with ``T(p) = M @ [x, y, 1]``."""
        return np.array([[1.0, 0.0, self.shift[0]], [0.0, 1.0, self.shift[1]]])

    def inverse(self) -> "ShiftTransform":
        return ShiftTransform(-self.shift)

    def to_dict(self) -> dict:
        return {"kind": "shift", "shift": self.shift.tolist(), "matrix": self.matrix().tolist()}


def _monomials(degree: int) -> list[tuple[int, int]]:
    """Exponents (i, j) of ``u^i v^j`` for total degree ≤ ``degree``, in a fixed order."""
    return [(t - j, j) for t in range(degree + 1) for j in range(t + 1)]


def _design(uv: np.ndarray, degree: int) -> np.ndarray:
    u, v = uv[:, 0], uv[:, 1]
    cols = []
    upow = [np.ones_like(u)]
    vpow = [np.ones_like(v)]
    for _ in range(degree):
        upow.append(upow[-1] * u)
        vpow.append(vpow[-1] * v)
    for i, j in _monomials(degree):
        cols.append(upow[i] * vpow[j])
    return np.stack(cols, axis=1)


class PolyTransform(Transform):
    """Polynomial displacement ``T(p) = p + C^T m(u, v)``, ``m`` the monomials up to ``degree``.

    coef: (n_monomials, 2) coefficients of the x and y displacement; centre (2,), scale: the
    normalisation ``(u, v) = (p - centre) / scale``.
    """

    def __init__(self, kind: str, coef: np.ndarray, centre: np.ndarray, scale: float):
        if kind not in _DEGREE:
            raise ConfigError(f"unknown polynomial kind {kind!r}; use affine, poly2 or poly3")
        self.kind = kind
        self.degree = _DEGREE[kind]
        n_mono = len(_monomials(self.degree))
        self.coef = np.asarray(coef, dtype=np.float64).reshape(n_mono, 2)
        self.centre = np.asarray(centre, dtype=np.float64).reshape(2)
        self.scale = float(scale)
        self.n_params = 2 * n_mono

    def _apply(self, xy):
        out = np.empty_like(xy)
        step = 1 << 18
        for s in range(0, len(xy), step):
            p = xy[s : s + step]
            uv = (p - self.centre) / self.scale
            out[s : s + step] = p + _design(uv, self.degree) @ self.coef
        return out

    def matrix(self) -> np.ndarray | None:
        """2×3 pixel matrix ``M`` (``T(p) = M @ [x, y, 1]``) for ``affine``, else None."""
        if self.degree != 1:
            return None
        a0, a1, a2 = self.coef  # rows: 1, u, v  (each a (dx, dy) pair)
        s, (cx, cy) = self.scale, self.centre
        lin = np.eye(2) + np.stack([a1, a2], axis=1) / s  # columns: d/dx, d/dy
        t = a0 - (a1 * cx + a2 * cy) / s
        return np.concatenate([lin, t[:, None]], axis=1)

    def inverse(self) -> "PolyTransform":
        """Exact inverse (affine only), expressed with the same normalisation."""
        m = self.matrix()
        if m is None:
            raise ConfigError(f"{self.kind} has no closed-form inverse; use invert_points instead")
        a = np.linalg.inv(m[:, :2])
        t = -a @ m[:, 2]
        return affine_from_matrix(np.concatenate([a, t[:, None]], axis=1), self.centre, self.scale)

    def to_dict(self) -> dict:
        d = {
            "kind": self.kind,
            "degree": self.degree,
            "monomials_uv": [list(e) for e in _monomials(self.degree)],
            "coef": self.coef.tolist(),
            "centre": self.centre.tolist(),
            "scale": self.scale,
            "formula": "T(p) = p + coef^T [u^i v^j], (u, v) = (p - centre) / scale",
        }
        m = self.matrix()
        if m is not None:
            d["matrix"] = m.tolist()
        return d


def affine_from_matrix(m: np.ndarray, centre=(0.0, 0.0), scale: float = 1.0) -> PolyTransform:
    """An ``affine`` :class:`PolyTransform` equal to the 2×3 pixel matrix ``m``."""
    m = np.asarray(m, dtype=np.float64).reshape(2, 3)
    centre = np.asarray(centre, dtype=np.float64)
    lin = m[:, :2] - np.eye(2)
    a1 = lin[:, 0] * scale
    a2 = lin[:, 1] * scale
    a0 = m[:, 2] + lin @ centre
    return PolyTransform("affine", np.stack([a0, a1, a2]), centre, scale)


def _tps_kernel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``φ(r) = r² log r`` between rows of ``a`` (n, 2) and ``b`` (m, 2)."""
    r2 = (
        (a[:, 0:1] - b[None, :, 0]) ** 2 + (a[:, 1:2] - b[None, :, 1]) ** 2
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        k = 0.5 * r2 * np.log(r2)
    k[r2 <= 0] = 0.0
    return k


class TPSTransform(Transform):
    """Thin-plate spline displacement ``T(p) = p + Σ c_k φ(|u - u_k|) + [1, u, v] A``.

    centres: (K, 2) normalised control points; kernel_coef (K, 2); affine_coef (3, 2); centre/scale:
    normalisation; smoothing: the λ used; effective_dof: trace of the smoother (per axis).
    """

    kind = "tps"

    def __init__(self, centres, kernel_coef, affine_coef, centre, scale, smoothing=0.0, effective_dof=0.0):
        self.centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        self.kernel_coef = np.asarray(kernel_coef, dtype=np.float64).reshape(-1, 2)
        self.affine_coef = np.asarray(affine_coef, dtype=np.float64).reshape(3, 2)
        self.centre = np.asarray(centre, dtype=np.float64).reshape(2)
        self.scale = float(scale)
        self.smoothing = float(smoothing)
        self.effective_dof = float(effective_dof)
        self.n_params = 2 * (len(self.centres) + 3)

    def _apply(self, xy):
        out = np.empty_like(xy)
        k = max(len(self.centres), 1)
        step = max(1024, int(4_000_000 // k))
        for s in range(0, len(xy), step):
            p = xy[s : s + step]
            uv = (p - self.centre) / self.scale
            disp = _design(uv, 1) @ self.affine_coef
            if len(self.centres):
                disp += _tps_kernel(uv, self.centres) @ self.kernel_coef
            out[s : s + step] = p + disp
        return out

    def to_dict(self) -> dict:
        return {
            "kind": "tps",
            "centres": self.centres.tolist(),
            "kernel_coef": self.kernel_coef.tolist(),
            "affine_coef": self.affine_coef.tolist(),
            "centre": self.centre.tolist(),
            "scale": self.scale,
            "smoothing": self.smoothing,
            "effective_dof": self.effective_dof,
            "formula": "T(p) = p + sum_k c_k phi(|u - u_k|) + [1, u, v] A, phi(r) = r^2 log r, "
            "(u, v) = (p - centre) / scale",
        }


# --------------------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------------------


def _prepare(ref_xy, mov_xy, weights):
    ref = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    mov = np.asarray(mov_xy, dtype=np.float64).reshape(-1, 2)
    if len(ref) != len(mov):
        raise ValueError(f"ref_xy has {len(ref)} points but mov_xy has {len(mov)}")
    if weights is None:
        w = np.ones(len(ref))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if len(w) != len(ref):
            raise ValueError(f"weights has {len(w)} values for {len(ref)} points")
    ok = np.isfinite(ref).all(1) & np.isfinite(mov).all(1) & np.isfinite(w) & (w > 0)
    ref, mov, w = ref[ok], mov[ok], w[ok]
    if len(w):
        w = w / w.mean()
    return ref, mov, w


def _normalisation(ref: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    centre = 0.5 * (lo + hi)
    scale = float(max(0.5 * (hi - lo).max(), 1.0))
    return centre, scale


def _too_few(kind: str, n: int, why: str = "") -> TooFewGCPsError:
    extra = f" ({why})" if why else ""
    return TooFewGCPsError(
        f"only {n} GCPs for a {kind} transform, which needs at least {MIN_POINTS[kind]}{extra}; "
        "use a simpler --transform, more tiles (--max-tiles) or a lower confidence threshold"
    )


def fit_transform(kind: str, ref_xy, mov_xy, weights=None, **opts) -> Transform:
    """Weighted least-squares fit of ``T`` with ``T(ref_xy) ≈ mov_xy``.

    kind: ``shift``, ``affine``, ``poly2``, ``poly3`` or ``tps``.
    ref_xy, mov_xy: (N, 2) reference / moving work pixels; weights: (N,) ≥ 0 or None (all 1).
    opts (tps only): ``smoothing`` = ``"auto"`` (default, GCV) or a float λ ≥ 0 in normalised units
    (``(K + λ W⁻¹) c + P a = d``); ``max_points`` (default 1500): more GCPs are merged into weighted
    cell means first (the fit is O(N³)); ``max_gcv_points`` caps the points used to choose λ.
    Raises :class:`~ufm_coreg.errors.TooFewGCPsError` when there are too few (or degenerate) points.
    """
    if kind not in KINDS:
        raise ConfigError(f"unknown transform {kind!r}; use one of {', '.join(KINDS)} or auto")
    ref, mov, w = _prepare(ref_xy, mov_xy, weights)
    n = len(ref)
    if n < MIN_POINTS[kind]:
        raise _too_few(kind, n)
    disp = mov - ref
    if kind == "shift":
        if opts:
            raise ConfigError(f"unknown options for a shift fit: {sorted(opts)}")
        return ShiftTransform((w[:, None] * disp).sum(0) / w.sum())
    centre, scale = _normalisation(ref)
    uv = (ref - centre) / scale
    if kind in _DEGREE:
        if opts:
            raise ConfigError(f"unknown options for a {kind} fit: {sorted(opts)}")
        a = _design(uv, _DEGREE[kind])
        sw = np.sqrt(w)[:, None]
        coef, _, rank, sv = np.linalg.lstsq(a * sw, disp * sw, rcond=None)
        if rank < a.shape[1] or (sv[-1] / sv[0] < 1e-10):
            raise _too_few(kind, n, "the points are degenerate, e.g. on one line")
        return PolyTransform(kind, coef, centre, scale)
    return _fit_tps(uv, disp, w, centre, scale, **opts)


def _aggregate(uv, disp, w, max_points: int):
    """Weighted cell means on the coarsest-needed square grid so that at most ``max_points`` remain.

    A thin-plate spline on N points costs O(N³) to fit and O(N) per evaluated point; GCPs closer
    than the cell size carry little extra shape information for a smooth warp, so they are merged
    (position and displacement averaged with their weights, weights summed).
    """
    extent = float(max(np.ptp(uv[:, 0]), np.ptp(uv[:, 1]), 1e-9))
    cell = extent / np.sqrt(max_points)
    while True:
        key = np.floor(uv / cell).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        m = int(inv.max()) + 1
        if m <= max_points:
            break
        cell *= 1.2
    ws = np.bincount(inv, weights=w, minlength=m)
    uv_c = np.column_stack([np.bincount(inv, weights=w * uv[:, k], minlength=m) for k in range(2)]) / ws[:, None]
    d_c = np.column_stack([np.bincount(inv, weights=w * disp[:, k], minlength=m) for k in range(2)]) / ws[:, None]
    return uv_c, d_c, ws / ws.mean()


def _fit_tps(uv, disp, w, centre, scale, smoothing="auto", max_points: int = 1500,
             max_gcv_points: int = 1500) -> TPSTransform:
    n = len(uv)
    if n > max_points:
        uv, disp, w = _aggregate(uv, disp, w, int(max_points))
        n = len(uv)
    p = _design(uv, 1)
    if np.linalg.matrix_rank(p) < 3:
        raise _too_few("tps", n, "the points are degenerate, e.g. on one line")
    if n == 3:  # no kernel freedom: exact affine
        coef = np.linalg.solve(p, disp)
        return TPSTransform(np.zeros((0, 2)), np.zeros((0, 2)), coef, centre, scale, 0.0, 3.0)
    if isinstance(smoothing, str):
        if smoothing != "auto":
            raise ConfigError(f"tps smoothing must be 'auto' or a number ≥ 0, got {smoothing!r}")
        eig = None
        if n > max_gcv_points:
            idx = np.random.default_rng(0).choice(n, max_gcv_points, replace=False)
            lam, _ = _tps_gcv(uv[idx], disp[idx], w[idx])
            lam *= n / max_gcv_points  # the data term grows with N, the roughness term does not
        else:
            lam, info = _tps_gcv(uv, disp, w)
            eig = info["eigenvalues"]
    else:
        eig = None
        lam = float(smoothing)
        if not lam >= 0:
            raise ConfigError(f"tps smoothing must be ≥ 0, got {smoothing!r}")
    lam = max(lam, 1e-9)
    k = _tps_kernel(uv, uv)
    sys = np.zeros((n + 3, n + 3))
    sys[:n, :n] = k + np.diag(lam / w)
    sys[:n, n:] = p
    sys[n:, :n] = p.T
    rhs = np.zeros((n + 3, 2))
    rhs[:n] = disp
    try:
        sol = np.linalg.solve(sys, rhs)
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(sys, rhs, rcond=None)[0]
    c, a = sol[:n], sol[n:]
    # effective degrees of freedom per axis: trace of the smoother matrix
    dof = float(3 + (eig / (eig + lam)).sum()) if eig is not None else _tps_dof(k, p, w, lam)
    return TPSTransform(uv, c, a, centre, scale, lam, dof)


def _tps_reduced(uv, w):
    """Eigen-decomposition of the weighted TPS kernel restricted to the affine null space."""
    sw = np.sqrt(w)
    k = _tps_kernel(uv, uv) * sw[:, None] * sw[None, :]
    p = _design(uv, 1) * sw[:, None]
    q, _ = np.linalg.qr(p, mode="complete")
    q2 = q[:, 3:]
    lam_k, u = np.linalg.eigh(q2.T @ k @ q2)
    return np.maximum(lam_k, 0.0), u, q2, sw


def _tps_gcv(uv, disp, w) -> tuple[float, dict]:
    """λ minimising GCV(λ) = N |(I - H) ỹ|² / tr(I - H)² (Wahba), both axes pooled."""
    n = len(uv)
    lam_k, u, q2, sw = _tps_reduced(uv, w)
    g = u.T @ (q2.T @ (disp * sw[:, None]))  # (n-3, 2)
    g2 = (g**2).sum(1)
    base = float(np.median(lam_k[lam_k > 0])) if (lam_k > 0).any() else 1.0
    grid = base * np.logspace(-7, 4, 45)
    scores = []
    for lam in grid:
        f = lam / (lam_k + lam)
        rss = (g2 * f**2).sum()
        tr = f.sum()  # trace(I - H) (the affine part contributes 0)
        scores.append(n * rss / max(tr, 1e-12) ** 2)
    i = int(np.argmin(scores))
    return float(grid[i]), {"grid": grid.tolist(), "gcv": [float(s) for s in scores], "eigenvalues": lam_k}


def _tps_dof(k, p, w, lam) -> float:
    n = len(w)
    if n > 1500:
        return float("nan")
    sw = np.sqrt(w)
    q, _ = np.linalg.qr(p * sw[:, None], mode="complete")
    q2 = q[:, 3:]
    ev = np.linalg.eigvalsh(q2.T @ (k * sw[:, None] * sw[None, :]) @ q2)
    ev = np.maximum(ev, 0.0)
    return float(3 + (ev / (ev + lam)).sum())


# --------------------------------------------------------------------------------------------------
# Residuals and statistics
# --------------------------------------------------------------------------------------------------


def residuals(T: Transform, gcps) -> np.ndarray:
    """(N, 2) ``T(ref_xy) - mov_xy`` in work pixels; ``gcps`` is a GCPSet or a (ref_xy, mov_xy) pair."""
    if isinstance(gcps, tuple):
        ref, mov = gcps
    else:
        ref, mov = gcps.ref_xy, gcps.mov_xy
    return T(np.asarray(ref, dtype=np.float64)) - np.asarray(mov, dtype=np.float64)


def rmse(res: np.ndarray) -> float:
    """Root mean square of the radial error of (N, 2) residuals (NaN when empty)."""
    res = np.asarray(res, dtype=np.float64).reshape(-1, 2)
    if not len(res):
        return float("nan")
    return float(np.sqrt((res**2).sum(1).mean()))


def ce90(res: np.ndarray) -> float:
    """90th percentile of the radial error of (N, 2) residuals (NaN when empty)."""
    res = np.asarray(res, dtype=np.float64).reshape(-1, 2)
    if not len(res):
        return float("nan")
    return float(np.percentile(np.hypot(res[:, 0], res[:, 1]), 90))


def invert_points(T: Transform, xy: np.ndarray, iterations: int = 20, tol: float = 1e-6) -> np.ndarray:
    """Solve ``T(p) = xy`` for ``p`` (moving work px → reference work px) by fixed-point iteration.

    Converges for transforms close to the identity (small rotations/scales, smooth distortions), which
    is every transform this engine accepts. Shift and affine use their exact inverse.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if isinstance(T, ShiftTransform) or (isinstance(T, PolyTransform) and T.degree == 1):
        return T.inverse()(xy)
    p = xy - T.displacement(xy)
    for _ in range(iterations):
        err = T(p) - xy
        p = p - err
        if np.abs(err).max(initial=0.0) < tol:
            break
    return p


# --------------------------------------------------------------------------------------------------
# Model choice (--transform auto)
# --------------------------------------------------------------------------------------------------

#: select_transform: a more complex kind must lower CV RMSE by this fraction ...
REL_GAIN = 0.10
#: ... and by at least this many pixels
ABS_GAIN_PX = 0.02
#: points needed per parameter for a kind to be a candidate
POINTS_PER_PARAM = 3
#: the TPS needs at least this many points to be a candidate
MIN_TPS_POINTS = 30


def _eligible(kind: str, n: int) -> bool:
    if kind == "tps":
        return n >= MIN_TPS_POINTS
    return n >= max(MIN_POINTS[kind], POINTS_PER_PARAM * N_PARAMS[kind])


def select_transform(
    ref_xy,
    mov_xy,
    weights=None,
    candidates: Sequence[str] = KINDS,
    folds: int = 5,
    seed: int = 0,
) -> tuple[Transform, dict]:
    """Choose the transform kind by K-fold cross-validation and fit it on all points.

    Each candidate with enough points (``POINTS_PER_PARAM`` = 3 points per parameter; TPS needs
    ``MIN_TPS_POINTS`` = 30) is fitted on K-1 folds and scored by the RMSE of the radial residual on
    the held-out fold (all folds pooled). Candidates are visited from simple to complex (the order of
    ``KINDS``); a more complex one replaces the current choice only if its CV RMSE is at least
    ``REL_GAIN`` (10 %) lower **and** lower by more than ``ABS_GAIN_PX`` (0.02 px). The folds are a
    deterministic permutation drawn from ``seed``.

    Returns ``(T, report)`` with report = ``{"chosen", "reason", "cv_rmse_px": {kind: value or None},
    "skipped": {kind: why}, "n_points", "folds"}``.
    Raises :class:`~ufm_coreg.errors.TooFewGCPsError` when no candidate has enough points.
    """
    ref, mov, w = _prepare(ref_xy, mov_xy, weights)
    n = len(ref)
    order = [k for k in KINDS if k in candidates]
    unknown = [k for k in candidates if k not in KINDS]
    if unknown:
        raise ConfigError(f"unknown transform candidates {unknown}; use {', '.join(KINDS)}")
    if not order:
        raise ConfigError("select_transform needs at least one candidate kind")
    folds = int(max(2, min(folds, n))) if n >= 2 else 1
    fold_of = np.empty(n, dtype=np.int64)
    if n:
        perm = np.random.default_rng(seed).permutation(n)
        fold_of[perm] = np.arange(n) % folds
    cv: dict[str, float | None] = {}
    skipped: dict[str, str] = {}
    for kind in order:
        if not _eligible(kind, n):
            need = MIN_TPS_POINTS if kind == "tps" else max(MIN_POINTS[kind], POINTS_PER_PARAM * N_PARAMS[kind])
            skipped[kind] = f"needs at least {need} points for cross-validation, has {n}"
            cv[kind] = None
            continue
        res = np.full((n, 2), np.nan)
        try:
            for f in range(folds):
                test = fold_of == f
                t = fit_transform(kind, ref[~test], mov[~test], w[~test])
                res[test] = t(ref[test]) - mov[test]
        except TooFewGCPsError as exc:
            skipped[kind] = f"a fold could not be fitted ({exc})"
            cv[kind] = None
            continue
        cv[kind] = rmse(res)
    scored = [k for k in order if cv.get(k) is not None]
    if not scored:
        simplest = order[0]
        if n >= MIN_POINTS[simplest]:
            # too few points to cross-validate: fall back to the simplest kind that can be fitted
            t = fit_transform(simplest, ref, mov, w)
            return t, {
                "chosen": simplest,
                "reason": f"only {n} GCPs, too few to cross-validate; using the simplest candidate {simplest}",
                "cv_rmse_px": cv,
                "skipped": skipped,
                "n_points": n,
                "folds": folds,
            }
        raise _too_few(simplest, n)
    chosen = scored[0]
    reason = f"{chosen} is the simplest candidate with enough points (CV RMSE {cv[chosen]:.3f} px)"
    for kind in scored[1:]:
        cur, new = cv[chosen], cv[kind]
        if new <= cur * (1.0 - REL_GAIN) and cur - new > ABS_GAIN_PX:
            reason = (
                f"{kind} lowers the cross-validated RMSE from {cur:.3f} px ({chosen}) to {new:.3f} px"
            )
            chosen = kind
    if chosen == scored[0] and len(scored) > 1:
        reason = (
            f"{chosen} (CV RMSE {cv[chosen]:.3f} px): no more complex candidate lowered it by "
            f"{REL_GAIN:.0%} and {ABS_GAIN_PX} px"
        )
    t = fit_transform(chosen, ref, mov, w)
    log.info("transform auto: %s", reason)
    return t, {
        "chosen": chosen,
        "reason": reason,
        "cv_rmse_px": cv,
        "skipped": skipped,
        "n_points": n,
        "folds": folds,
    }
