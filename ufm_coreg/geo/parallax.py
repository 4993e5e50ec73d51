"""Band-to-band parallax in a GCP set: objects above the ground moving along one direction.

A pushbroom sensor (Landsat OLI, Sentinel-2 MSI) sees each band from a slightly different
along-track angle, a fraction of a second apart, so an object at height ``h`` above the ground
(a cloud, haze, a tall building) appears moved between two bands by ``h`` times one fixed
direction, the along-track direction on the image. On a staggered focal plane the sign of that
motion can change from one detector module's strip to the next (on the shared Landsat-8 scene it
flips at a module boundary near column 500); its direction does not. Clouds come in every height,
so their GCPs spread *along a line* of residuals, not around a second offset::

    displacement_i = ground(x_i) + h_i · p          (p a unit vector, h_i of either sign)

:func:`parallax_heights` estimates the direction ``p`` (the principal direction of the residuals to
a robust field), the ground's field (the cross component, across ``p``, of every GCP, clouds
included, is noise about one smooth field; along ``p`` the ground is the simplest field that
explains the most weight of GCPs) and each GCP's height, and says whether the set shows parallax:
enough GCPs with a significant height, whose residuals lie on the line (their cross component as
small as the ground's) and which the model explains much better than one cubic field does (a smooth
distortion is one field). :func:`exclude_parallax` drops those GCPs from a
:class:`~ufm_coreg.geo.gcps.GCPSet`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .gcps import GCPSet

log = logging.getLogger(__name__)

__all__ = ["ParallaxConfig", "parallax_heights", "exclude_parallax"]

_MAD = 1.4826
#: residuals larger than this (px) to a robust field of all GCPs do not orient the parallax direction
GROSS_PX = 5.0
#: the ground field's random samples are scored on at most this many GCPs
SCORE_POINTS = 1500


@dataclass(frozen=True)
class ParallaxConfig:
    """Parameters of :func:`parallax_heights`.

    height_sigmas: a GCP's height is significant beyond this many noise scales (the robust scale of
        the cross component, the GCPs' noise) ...
    min_height_px: ... and beyond this (px).
    min_sigma_px: the noise scale is never taken below this (px).
    min_points: at least this many GCPs with a significant height ...
    min_share: ... holding at least this share of the weight.
    max_cross_ratio: the GCPs with a height lie on the line: the robust scale of their cross
        component is at most this multiple of the ground GCPs'.
    min_elongation: ... and their heights spread at least this many times their cross scale.
    max_gain: the model's residual scale (the ground GCPs' both components, the others' cross
        component) is at most this share of one cubic field's over the same GCPs.
    min_ground_extent: the ground is everywhere, clouds are local: the ground GCPs' convex hull covers
        at least this share of all GCPs' (a dense cloud deck that holds more weight than the ground
        is not taken for it).
    max_along_excess_px: the affine part of the ground's field changes across the GCPs' extent along
        the direction by at most this much more than across it (px, :func:`_tilt`): a rotation or a
        scale moves the image both ways alike, a ground that only tilts along the parallax direction
        passes through a cloud deck.
    order_gain: the ground's field is searched as a quadratic only when a quadratic explains more than
        this many times the weight an affine one does (:func:`_ground`).
    samples: random minimal samples of the ground field's search.
    """

    height_sigmas: float = 3.0
    min_height_px: float = 0.1
    min_sigma_px: float = 0.02
    min_points: int = 8
    min_share: float = 0.10
    max_cross_ratio: float = 2.0
    min_elongation: float = 4.0
    max_gain: float = 0.6
    min_ground_extent: float = 0.7
    max_along_excess_px: float = 2.0
    order_gain: float = 1.25
    samples: int = 3000

    def __post_init__(self):
        for name in ("height_sigmas", "min_height_px", "min_sigma_px", "min_share", "max_cross_ratio",
                     "min_elongation", "max_gain", "min_ground_extent", "max_along_excess_px",
                     "order_gain"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"parallax option {name} must be a number ≥ 0, got {v!r}")
        for name in ("min_points", "samples"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"parallax option {name} must be an integer ≥ 1, got {v!r}")


def _scale(x: np.ndarray) -> float:
    if not len(x):
        return 0.0
    return float(_MAD * np.median(np.abs(x - np.median(x))))


def _hull_area(xy: np.ndarray) -> float:
    if len(xy) < 3:
        return 0.0
    import cv2

    return float(cv2.contourArea(cv2.convexHull(xy.astype(np.float32))))


def _tilt(xy: np.ndarray, v: np.ndarray) -> float:
    """How much the affine part of a field ``v`` at the GCPs changes across their extent (px): the norm
    of its gradient times the extent (the same for both components of a rotation or a scale, whatever
    the scene's shape)."""
    a = _design(xy, 1)
    coef = np.linalg.lstsq(a, v, rcond=None)[0]
    return float(2.0 * np.hypot(coef[1], coef[2]))


def _design(xy: np.ndarray, order: int) -> np.ndarray:
    c = xy.mean(0)
    s = max(float(np.abs(xy - c).max()), 1.0)
    u = (xy - c) / s
    cols = [np.ones(len(u))]
    for n in range(1, order + 1):
        for i in range(n + 1):
            cols.append(u[:, 0] ** (n - i) * u[:, 1] ** i)
    return np.column_stack(cols)


def _wlstsq(a: np.ndarray, y: np.ndarray, w: np.ndarray, use: np.ndarray) -> np.ndarray:
    sw = np.sqrt(w[use])
    coef, *_ = np.linalg.lstsq(a[use] * sw[:, None], y[use] * (sw[:, None] if y.ndim > 1 else sw), rcond=None)
    return coef


def _trimmed(a: np.ndarray, y: np.ndarray, w: np.ndarray, k: float = 3.0) -> np.ndarray:
    """Weighted least squares trimmed at ``k`` robust scales (three passes): the fitted values."""
    use = np.ones(len(y), bool)
    fit = np.zeros_like(y)
    for _ in range(3):
        if use.sum() < a.shape[1]:
            break
        fit = a @ _wlstsq(a, y, w, use)
        r = y - fit
        rr = np.abs(r).max(1) if r.ndim > 1 else np.abs(r)
        new = rr <= max(k * _scale(r.ravel() if r.ndim > 1 else r), 1e-6)
        if np.array_equal(new, use):
            break
        use = new
    return fit


def _refine(a: np.ndarray, y: np.ndarray, w: np.ndarray, inl: np.ndarray, t: float):
    """Least squares on the inliers within ``t``, repeated until they no longer change."""
    for _ in range(20):
        if inl.sum() < a.shape[1]:
            return None
        fit = a @ _wlstsq(a, y, w, inl)
        new = np.abs(y - fit) <= t
        if np.array_equal(new, inl):
            break
        inl = new
    return fit, inl


def _ground_along(a: np.ndarray, y: np.ndarray, w: np.ndarray, t: float, samples: int, ar=None):
    """``(key, fitted values, inliers)`` of the field of design ``a`` with the largest weight of GCPs
    within ``t`` of ``y``, or None. Candidates: the densest value of ``y`` (its mode, a constant) and
    random minimal samples (a fixed seed), each refined on its inliers as a field of design ``ar``
    (default ``a``); the best by inlier weight, then by the inliers' residual sum."""
    n, p = a.shape
    cands = []
    ys = np.sort(y)
    cw = np.concatenate([[0.0], np.cumsum(w[np.argsort(y)])])
    lo = np.searchsorted(ys, ys - t, "left")
    hi = np.searchsorted(ys, ys + t, "right")
    i = int(np.argmax(cw[hi] - cw[lo]))
    cands.append(np.abs(y - ys[i]) <= t)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, n, (samples, p))
    sub = a[idx]  # (S, p, p); a sample that repeats a GCP is singular
    ok = np.abs(np.linalg.det(sub)) > 1e-9
    coef = np.linalg.solve(sub[ok], y[idx[ok]][..., None])[..., 0]  # (S', p)
    # the samples are scored on at most SCORE_POINTS GCPs, the best ones refined on all
    sel = np.sort(rng.choice(n, SCORE_POINTS, replace=False)) if n > SCORE_POINTS else np.arange(n)
    score = ((np.abs(y[sel][None, :] - coef @ a[sel].T) <= t) * w[sel][None, :]).sum(1)
    for j in np.argsort(-score, kind="stable")[:10]:
        cands.append(np.abs(y - a @ coef[j]) <= t)
    best = None
    for inl in cands:
        out = _refine(a if ar is None else ar, y, w, inl, t)
        if out is None:
            continue
        fit, inl = out
        key = (float(w[inl].sum()), -float(np.abs(y - fit)[inl].sum()))
        if best is None or key > best[0]:
            best = (key, fit, inl)
    return best


def _ground(xy: np.ndarray, along: np.ndarray, w: np.ndarray, t: float, cfg: "ParallaxConfig"):
    """The ground's along component ``(fitted values, ground mask, search order)``.

    The simplest field that explains the ground: an affine field searched (:func:`_ground_along`) and
    refined as a quadratic, unless a quadratic search explains more than ``order_gain`` times the
    weight an affine one does (the pair's own distortion is curved); then the quadratic is found from
    the mode of the residuals to a robust quadratic field of all GCPs (a constant correction of it,
    refined as a quadratic), which bends less towards a cloud deck than a free quadratic search."""
    a1, a2 = _design(xy, 1), _design(xy, 2)
    one = _ground_along(a1, along, w, t, cfg.samples)
    two = _ground_along(a2, along, w, t, cfg.samples)
    if one is None or two is None:
        return None
    if two[0][0] <= cfg.order_gain * one[0][0]:
        best = _ground_along(a1, along, w, t, cfg.samples, ar=a2)
        return None if best is None else (best[1], best[2], 1)
    base = _trimmed(a2, along, w, k=5.0)
    best = _ground_along(_design(xy, 0), along - base, w, t, cfg.samples, ar=a2)
    return None if best is None else (best[1] + base, best[2], 2)


def _direction(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Unit principal direction of residuals (weighted second moment), pointing down the rows (or
    right when it lies along them)."""
    m = (r * w[:, None]).T @ r / max(w.sum(), 1e-12)
    ev, vec = np.linalg.eigh(m)
    p = vec[:, int(np.argmax(ev))]
    if p[1] < 0 or (p[1] == 0 and p[0] < 0):
        p = -p
    return p


def parallax_heights(ref_xy: np.ndarray, disp: np.ndarray, weights: np.ndarray,
                     config: ParallaxConfig | None = None) -> tuple[np.ndarray, dict]:
    """Whether GCPs move along one parallax direction against the ground, and which are the ground.

    ref_xy, disp: (N, 2) reference positions and displacements (moving − reference, px); weights (N,).
    The ground moves by a quadratic field (a shift, affine or gradual distortion of the pair); each
    other GCP by the same field plus ``h_i · p`` (module docstring). ``p`` is the principal direction of
    the residuals to a robust quadratic field of all GCPs, re-estimated from the GCPs with a height;
    the cross component (across ``p``) of every GCP is fitted by one robust quadratic field, whose
    robust residual scale is the noise ``sigma``; the along component of the ground is the field
    with the largest weight of GCPs within ``t = max(height_sigmas · sigma, min_height_px)``,
    affine unless the pair's own distortion is curved (:func:`_ground`); a GCP's height is its along
    residual to it, significant beyond ``t``.

    Returns ``(keep, entry)``: keep (N,) bool, True for the ground (all True when no parallax is
    found); entry = ``{"name": "parallax", "found", "in", "out", "n_in", "n_out", ...}`` (a stage of
    the report's GCP stages) with the evidence: ``direction`` ([dx, dy] unit vector in work px, x
    right, y down, pointing down the rows), ``direction_deg`` (its angle from the down direction,
    ``atan2(dx, dy)``), ``ground_search_order`` (1: the ground found as an affine field, 2: as a
    quadratic, :func:`_ground`), ``sigma_px`` (noise), ``threshold_px`` (``t``), ``n_height`` (GCPs
    with a significant height), ``share`` (their weight), ``cross_ratio``, ``elongation``,
    ``sigma_model_px``, ``sigma_one_field_px``, ``ground_extent``, ``along_tilt_px`` and
    ``cross_tilt_px`` (the tests of :class:`ParallaxConfig`); when found
    also ``n_excluded``, ``height_px`` ({"min", "p10", "median", "p90", "max"} of the excluded GCPs'
    heights, px along ``direction``),
    ``n_positive`` / ``n_negative`` (heights of either sign: the staggered detector modules) and
    ``bbox`` ([x0, y0, x1, y1] reference px).
    """
    cfg = config if config is not None else ParallaxConfig()
    xy = np.asarray(ref_xy, np.float64).reshape(-1, 2)
    d = np.asarray(disp, np.float64).reshape(-1, 2)
    w = np.maximum(np.asarray(weights, np.float64).ravel(), 0.0)
    n = len(xy)
    keep = np.ones(n, bool)
    entry = {"name": "parallax", "found": False, "in": n, "out": n, "n_in": n, "n_out": n}
    if n < 2 * max(cfg.min_points, 10) or w.sum() <= 0:
        return keep, {**entry, "note": "too few GCPs to look for parallax"}
    a2 = _design(xy, 2)
    r0 = d - _trimmed(a2, d, w, k=5.0)
    small = np.hypot(*r0.T) <= GROSS_PX  # gross outliers do not orient the line
    p = _direction(r0[small], w[small])

    def heights(p):
        q = np.array([-p[1], p[0]])
        along, cross = d @ p, d @ q
        ec = cross - _trimmed(a2, cross, w)
        sigma = max(_scale(ec), cfg.min_sigma_px)
        t = max(cfg.height_sigmas * sigma, cfg.min_height_px)
        return ec, sigma, t, _ground(xy, along, w, t, cfg), along

    for _ in range(3):  # the direction again from the GCPs with a height, against the ground found
        ec, sigma, t, best, along = heights(p)
        if best is None:
            return keep, {**entry, "note": "no ground field"}
        high = ~best[1]
        if high.sum() < 3:
            break
        r = np.column_stack([along - best[0], ec])[high] @ np.array([p, [-p[1], p[0]]])
        p_new = _direction(r, w[high])
        if float(abs(p_new @ p)) > np.cos(np.radians(1.0)):
            break
        p = p_new
    else:
        ec, sigma, t, best, along = heights(p)
        if best is None:
            return keep, {**entry, "note": "no ground field"}
    fit_a, ground, ground_order = best
    h = along - fit_a
    high = ~ground
    share = float(w[high].sum() / max(w.sum(), 1e-12))
    s_cross_g = max(_scale(ec[ground]), cfg.min_sigma_px)
    s_cross_h = _scale(ec[high]) if high.sum() >= 3 else 0.0
    cross_ratio = s_cross_h / s_cross_g
    elongation = (float(np.sqrt(np.mean(h[high] ** 2))) / max(s_cross_h, cfg.min_sigma_px)) if high.any() else 0.0
    # the model against one cubic field, both on the GCPs the model explains (gross outliers of the
    # cross component left out)
    expl = np.abs(ec) <= 5.0 * sigma
    cubic = d - _trimmed(_design(xy, 3), d, w)
    g, e = ground & expl, expl
    sigma_model = float(np.sqrt((np.sum(h[g] ** 2) + np.sum(ec[e] ** 2)) / max(g.sum() + e.sum(), 1)))
    sigma_one = float(np.sqrt(np.sum(cubic[e] ** 2) / max(2 * e.sum(), 1)))
    extent = _hull_area(xy[ground]) / max(_hull_area(xy), 1e-9)
    along_tilt, cross_tilt = _tilt(xy, fit_a), _tilt(xy, d @ np.array([-p[1], p[0]]) - ec)
    stats = {"direction": [round(float(v), 4) for v in p],
             "direction_deg": round(float(np.degrees(np.arctan2(p[0], p[1]))), 2),
             "ground_search_order": ground_order, "sigma_px": round(sigma, 4), "threshold_px": round(t, 4),
             "n_height": int(high.sum()),
             "share": round(share, 4), "cross_ratio": round(cross_ratio, 3), "elongation": round(elongation, 3),
             "sigma_model_px": round(sigma_model, 4), "sigma_one_field_px": round(sigma_one, 4),
             "ground_extent": round(extent, 3), "along_tilt_px": round(along_tilt, 3),
             "cross_tilt_px": round(cross_tilt, 3)}
    found = (high.sum() >= cfg.min_points and share >= cfg.min_share and cross_ratio <= cfg.max_cross_ratio
             and elongation >= cfg.min_elongation and sigma_model <= cfg.max_gain * sigma_one
             and extent >= cfg.min_ground_extent and along_tilt - cross_tilt <= cfg.max_along_excess_px)
    if not found:
        return keep, {**entry, **stats}
    keep = ground
    hh, ex = h[high], xy[high]
    entry.update(found=True, out=int(keep.sum()), n_out=int(keep.sum()), n_excluded=int(high.sum()),
                 height_px={k: round(float(v), 3) for k, v in
                            zip(("min", "p10", "median", "p90", "max"), np.percentile(hh, [0, 10, 50, 90, 100]))},
                 n_positive=int((hh > 0).sum()), n_negative=int((hh < 0).sum()),
                 bbox=[float(ex[:, 0].min()), float(ex[:, 1].min()), float(ex[:, 0].max()), float(ex[:, 1].max())],
                 **stats)
    log.info("parallax found and excluded: %d GCPs moving along (%.2f, %.2f) by %.2f to %.2f px against the ground",
             entry["n_excluded"], *p, entry["height_px"]["min"], entry["height_px"]["max"])
    return keep, entry


def exclude_parallax(gcps: GCPSet, config: ParallaxConfig | None = None) -> tuple[GCPSet, dict]:
    """:func:`parallax_heights` on a :class:`GCPSet` (its weights, :meth:`GCPSet.weights`): the ground
    GCPs and the report entry."""
    if not len(gcps):
        return gcps, {"name": "parallax", "found": False, "in": 0, "out": 0, "n_in": 0, "n_out": 0}
    keep, entry = parallax_heights(gcps.ref_xy, gcps.displacement(), gcps.weights(), config)
    return (gcps.subset(keep) if entry["found"] else gcps), entry
