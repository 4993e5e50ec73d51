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
  chosen by spatial cross-validation unless given (see :func:`select_transform`).

Polynomials and the TPS work in *normalised* coordinates ``u = (x - cx) / s``, ``v = (y - cy) / s``
(centre and half-extent of the fitting points' bounding box) so the normal equations stay well
conditioned; ``to_dict`` stores those constants so a saved solution re-applies exactly.

Fits are weighted least squares: ``minimise Σ w_i |T(ref_i) - mov_i|²``; pass ``weights`` =
``confidence / sigma2`` (:meth:`ufm_coreg.geo.gcps.GCPSet.weights`) for the usual inverse-variance
weighting.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..errors import ConfigError, TooFewGCPsError
from .spatial_cv import BlockCV, Neighbourhoods, Smoother, cv_buffer_px, cv_rmse, held_out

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
    "cv_buffer_px",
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
#: the most kernel centres of a TPS (more GCPs get weighted cell means as centres)
TPS_MAX_CENTRES = 400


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
    opts (tps only): ``smoothing`` = ``"auto"`` (default: the λ that minimises the spatial
    cross-validation error, see :func:`spatial_cv`) or a float λ ≥ 0 in normalised units
    (``minimise Σ w (d - f)² + λ J(f)``, weights normalised to mean 1); ``max_points`` (default
    ``TPS_MAX_CENTRES``): the most kernel centres, more GCPs get weighted cell means as centres (all
    GCPs stay in the fit, so the cost is O(N·K²)); ``buffer_px``: the spatial-CV buffer (default
    :func:`cv_buffer_px`).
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
    return _fit_tps(ref, uv, disp, w, centre, scale, **opts)[0]


def _aggregate(uv, disp, w, max_points: int):
    """Weighted cell means on the coarsest-needed square grid so that at most ``max_points`` remain.

    Returns ``(uv, disp, weights)`` of the cells (weights summed, then normalised to mean 1).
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


def _tps_design(uv: np.ndarray, centres: np.ndarray):
    """Design (N, K) and penalty (K, K) of a TPS with kernel ``centres`` (K, 2): columns
    ``φ(|u - c|) N`` (N: a basis of the kernel coefficients with ``Pcᵀ c = 0``) then ``[1, u, v]``;
    the penalty is the bending energy ``γᵀ Nᵀ K_cc N γ``. Returns ``(x, omega, N)``."""
    k = len(centres)
    q, _ = np.linalg.qr(_design(centres, 1), mode="complete")
    null = q[:, 3:]
    x = np.hstack([_tps_kernel(uv, centres) @ null, _design(uv, 1)])
    omega = np.zeros((k, k))
    omega[: k - 3, : k - 3] = null.T @ _tps_kernel(centres, centres) @ null
    return x, omega, null


def _choose_lambda(sm: Smoother, blocks: "Neighbourhoods", max_blocks: int = 256) -> tuple[float, float]:
    """λ minimising the spatial-CV RMSE of up to ``max_blocks`` evenly picked held-out points: 14
    values of λ whose effective degrees of freedom are log-spaced from the affine part to 70 % of
    the basis, then a golden-section search (log λ) between the best one's neighbours.
    Returns ``(λ, CV RMSE on those points)``."""
    sel = np.unique(np.linspace(0, len(blocks) - 1, min(len(blocks), max_blocks)).round().astype(int))
    cvs = BlockCV(sm, blocks, sel)

    def score(t):
        v = cv_rmse(cvs.residuals(float(np.exp(t))))[0]
        return v if np.isfinite(v) else np.inf

    e = sm.e
    pos = e[e > 1e-12 * max(float(e.max(initial=0.0)), 1e-300)]
    if not len(pos):
        return 0.0, cv_rmse(cvs.residuals(0.0))[0]
    n0, r = len(e) - len(pos), len(e)
    targets = n0 + (r - n0) * np.geomspace(0.5 / max(r - n0, 1), 0.7, 14)
    lo = np.full(len(targets), np.log(1e-6 / pos.max()))
    hi = np.full(len(targets), np.log(1e6 / pos.min()))
    for _ in range(60):  # bisection on log λ: dof(λ) decreases with λ
        mid = 0.5 * (lo + hi)
        dof = (1.0 / (1.0 + np.exp(mid)[:, None] * e[None])).sum(1)
        hi = np.where(dof < targets, mid, hi)
        lo = np.where(dof < targets, lo, mid)
    ts = 0.5 * (lo + hi)
    scores = [score(t) for t in ts]
    i = int(np.argmin(scores))
    best_t, best = ts[i], scores[i]
    a, b = ts[max(i - 1, 0)], ts[min(i + 1, len(ts) - 1)]
    g = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = score(c), score(d)
    for _ in range(8):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = score(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = score(d)
    for t, f in ((c, fc), (d, fd)):
        if f < best:
            best_t, best = t, f
    return float(np.exp(best_t)), float(best)


def _fit_tps(ref, uv, disp, w, centre, scale, smoothing="auto", max_points: int | None = None,
             buffer_px: float | None = None, blocks: "Neighbourhoods | None" = None):
    """TPS fit; returns ``(TPSTransform, smoother, λ, blocks)`` (blocks None unless λ was chosen)."""
    n = len(uv)
    if np.linalg.matrix_rank(_design(uv, 1)) < 3:
        raise _too_few("tps", n, "the points are degenerate, e.g. on one line")
    auto = isinstance(smoothing, str)
    if auto and smoothing != "auto":
        raise ConfigError(f"tps smoothing must be 'auto' or a number ≥ 0, got {smoothing!r}")
    if not auto and not float(smoothing) >= 0:
        raise ConfigError(f"tps smoothing must be ≥ 0, got {smoothing!r}")
    k = int(max_points or TPS_MAX_CENTRES)
    k = min(k, n)
    centres = np.unique(np.round(uv, 12), axis=0)
    if len(centres) > k:
        centres = _aggregate(uv, disp, w, k)[0]
    if len(centres) < 4:  # no kernel freedom left: the affine part only
        centres = np.zeros((0, 2))
        x, omega, null = _design(uv, 1), None, np.zeros((0, 0))
    else:
        x, omega, null = _tps_design(uv, centres)
    sm = Smoother(x, w, disp, omega, null=slice(x.shape[1] - 3, None))
    if auto:
        if blocks is None:
            blocks = Neighbourhoods(ref, buffer_px or cv_buffer_px(ref))
        lam = _choose_lambda(sm, blocks)[0] if omega is not None else 0.0
    else:
        lam = float(smoothing)
    beta = sm.coef(lam)
    kc = len(centres)
    kernel = null @ beta[: max(kc - 3, 0)] if kc else np.zeros((0, 2))
    affine = beta[max(kc - 3, 0):]
    T = TPSTransform(centres, kernel, affine, centre, scale, lam, sm.dof(lam))
    return T, sm, lam, blocks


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
    folds: int | None = None,
    seed: int | None = None,
    buffer_px: float | None = None,
    min_buffer_px: float = 0.0,
) -> tuple[Transform, dict]:
    """Choose the transform kind by spatial cross-validation and fit it on all points.

    **Spatial CV** (h-block leave-one-out): every GCP is predicted by a fit from which all GCPs
    within ``buffer_px`` of it (default :func:`cv_buffer_px`: 1.5 mean GCP spacings, or
    ``min_buffer_px``, the matcher's support, when larger) are left out,
    so no training point is a near neighbour of the predicted one. Random K-fold CV would let
    neighbouring GCPs, whose errors are correlated (overlapping correlation patches, the same content
    seen by overlapping tiles), predict each other, and a near-interpolating TPS would win by fitting
    that correlated noise. Every fit here is a (penalised) linear least-squares smoother, so all
    held-out residuals come in closed form from one fit per kind (the leave-out lemma for blocks,
    exact). The TPS's λ is the one that minimises the same CV error on up to 256 evenly picked points
    (one parameter: its optimism is far below the selection margin), its centres at most
    ``TPS_MAX_CENTRES`` weighted cell means; its CV RMSE is then taken over all points.

    Candidates need ``POINTS_PER_PARAM`` = 3 points per parameter (TPS: ``MIN_TPS_POINTS`` = 30) and
    a score on at least 80 % of the points (a point whose neighbourhood holds nearly all points
    cannot be predicted). They are visited from simple to complex (the order of ``KINDS``); a more
    complex one replaces the current choice only if its CV RMSE (radial, unweighted, over the scored
    points) is at least ``REL_GAIN`` (10 %) lower **and** lower by more than ``ABS_GAIN_PX``
    (0.02 px) than that of *every* simpler candidate. Deterministic; ``folds`` and ``seed`` are
    accepted and unused.

    Returns ``(T, report)`` with report = ``{"chosen", "reason", "cv_rmse_px": {kind: value or None},
    "skipped": {kind: why}, "n_points", "folds" (number of held-out sets), "cv": {"method",
    "buffer_px", "n_blocks", "n_scored": {kind: n}}, "tps": {"smoothing",
    "effective_dof", "n_centres"} (when scored)}``.
    Raises :class:`~ufm_coreg.errors.TooFewGCPsError` when no candidate has enough points.
    """
    ref, mov, w = _prepare(ref_xy, mov_xy, weights)
    n = len(ref)
    order = _candidate_order(candidates)
    scores = _cross_validate(ref, mov, w, order, buffer_px, min_buffer_px)
    scored = [k for k in order if scores.cv.get(k) is not None]
    if not scored:
        return _fallback_without_cv(order[0], ref, mov, w, scores)
    chosen, reason = _choose_kind(scored, scores.cv)
    t = scores.fitted.get(chosen) or fit_transform(chosen, ref, mov, w)
    log.info("transform auto: %s", reason)
    rep = _selection_report(chosen, reason, n, scores)
    if scores.tps_info:
        rep["tps"] = scores.tps_info
    return t, rep


def _candidate_order(candidates: Sequence[str]) -> list[str]:
    """The candidate kinds in the order of ``KINDS`` (simple to complex); ConfigError for an unknown
    kind or none at all."""
    order = [k for k in KINDS if k in candidates]
    unknown = [k for k in candidates if k not in KINDS]
    if unknown:
        raise ConfigError(f"unknown transform candidates {unknown}; use {', '.join(KINDS)}")
    if not order:
        raise ConfigError("select_transform needs at least one candidate kind")
    return order


@dataclass
class _CVScores:
    """What :func:`_cross_validate` found, kind by kind."""

    #: kind -> CV RMSE (px), None when the kind was not scored
    cv: dict = field(default_factory=dict)
    #: kind -> why it was not scored
    skipped: dict = field(default_factory=dict)
    #: kind -> number of points with a held-out prediction
    scored_n: dict = field(default_factory=dict)
    #: kind -> its fit on all points, when scoring produced one (the TPS)
    fitted: dict = field(default_factory=dict)
    #: the TPS's smoothing, effective degrees of freedom and centre count, when it was scored
    tps_info: dict = field(default_factory=dict)
    #: the held-out neighbourhoods, None with fewer than two points
    blocks: "Neighbourhoods | None" = None

    def cv_summary(self) -> dict:
        b = self.blocks
        return {"method": "h-block leave-one-out", "buffer_px": b.buffer if b else None,
                "n_blocks": len(b) if b else 0, "n_scored": self.scored_n}


def _cross_validate(ref, mov, w, order, buffer_px, min_buffer_px) -> _CVScores:
    """The h-block leave-one-out CV RMSE of every kind in ``order`` (or why it has none)."""
    import time

    n = len(ref)
    out = _CVScores()
    if n >= 2:
        buffer = float(buffer_px) if buffer_px else cv_buffer_px(ref, min_buffer_px)
        out.blocks = Neighbourhoods(ref, buffer)
        centre, scale = _normalisation(ref)
        uv = (ref - centre) / scale
        disp = mov - ref
    seconds: dict[str, float] = {}
    for kind in order:
        if out.blocks is None or not _eligible(kind, n):
            need = MIN_TPS_POINTS if kind == "tps" else max(MIN_POINTS[kind], POINTS_PER_PARAM * N_PARAMS[kind])
            out.skipped[kind] = f"needs at least {need} points for cross-validation, has {n}"
            out.cv[kind] = None
            continue
        t0 = time.perf_counter()
        res = _held_out_residuals(kind, out, ref, uv, disp, w, centre, scale)
        if res is None:
            out.cv[kind] = None
            continue
        value, k = cv_rmse(res)
        seconds[kind] = round(time.perf_counter() - t0, 4)
        out.scored_n[kind] = k
        if k < 0.8 * n:
            out.skipped[kind] = (f"only {k} of {n} points could be predicted from outside their "
                                 f"{out.blocks.buffer:.0f}-px neighbourhoods")
            out.cv[kind] = None
            continue
        out.cv[kind] = value
    log.debug("transform auto: CV seconds per kind %s", seconds)
    return out


def _held_out_residuals(kind, out: _CVScores, ref, uv, disp, w, centre, scale):
    """The held-out residuals of one kind's fit, or None (with the reason in ``out.skipped``) when
    it cannot be fitted; the TPS's fit and its smoothing go into ``out`` as well."""
    if kind == "tps":
        try:
            T, sm, lam, _ = _fit_tps(ref, uv, disp, w, centre, scale, blocks=out.blocks)
        except TooFewGCPsError as exc:
            out.skipped[kind] = f"could not be fitted ({exc})"
            return None
        out.fitted[kind] = T
        out.tps_info = {"smoothing": lam, "effective_dof": T.effective_dof, "n_centres": len(T.centres)}
        return held_out(sm, out.blocks, lam)
    x = np.ones((len(ref), 1)) if kind == "shift" else _design(uv, _DEGREE[kind])
    sm = Smoother(x, w, disp)
    if not sm.full_rank:
        out.skipped[kind] = "the points are degenerate for this kind (e.g. on one line)"
        return None
    return held_out(sm, out.blocks, 0.0)


def _fallback_without_cv(simplest: str, ref, mov, w, scores: _CVScores) -> tuple[Transform, dict]:
    """No kind could be cross-validated: the simplest candidate when it can be fitted at all."""
    n = len(ref)
    if n < MIN_POINTS[simplest]:
        raise _too_few(simplest, n)
    t = fit_transform(simplest, ref, mov, w)
    reason = f"only {n} GCPs, too few to cross-validate; using the simplest candidate {simplest}"
    return t, _selection_report(simplest, reason, n, scores)


def _choose_kind(scored: list[str], cv: dict) -> tuple[str, str]:
    """``(kind, reason)``: the simplest scored kind unless a more complex one beats every simpler one
    by ``REL_GAIN`` and ``ABS_GAIN_PX``."""
    chosen = scored[0]
    reason = f"{chosen} is the simplest candidate with enough points (CV RMSE {cv[chosen]:.3f} px)"
    for i, kind in enumerate(scored[1:], 1):
        # against the best simpler candidate, not only the current choice: a model that is only a
        # little better than one which itself just missed the margin has not earned its complexity
        best = min(cv[k] for k in scored[:i])
        new = cv[kind]
        if new <= best * (1.0 - REL_GAIN) and best - new > ABS_GAIN_PX:
            reason = (
                f"{kind} lowers the cross-validated RMSE from {cv[chosen]:.3f} px ({chosen}) to {new:.3f} px"
            )
            chosen = kind
    if chosen == scored[0] and len(scored) > 1:
        reason = (
            f"{chosen} (CV RMSE {cv[chosen]:.3f} px): no more complex candidate lowered the best simpler "
            f"one by {REL_GAIN:.0%} and {ABS_GAIN_PX} px"
        )
    return chosen, reason


def _selection_report(chosen: str, reason: str, n: int, scores: _CVScores) -> dict:
    report_cv = scores.cv_summary()
    return {
        "chosen": chosen,
        "reason": reason,
        "cv_rmse_px": scores.cv,
        "skipped": scores.skipped,
        "n_points": n,
        "folds": report_cv["n_blocks"],
        "cv": report_cv,
    }
