"""The fitted correction against its measured uncertainty: is it different from doing nothing?

:func:`significance` measures the correction ``T(q) - q`` at check points over the overlap and its
standard error (spatial block bootstrap of the GCPs and the sandwich covariance of the fit, the
larger), with an F test against the identity; :func:`do_no_harm_evidence` turns that into the
"already aligned" decision of :func:`ufm_coreg.geo.quality.assess` (docs/trust.md, "significance")
and :func:`already_aligned_reason` into its reason (code ``already_aligned``, :mod:`ufm_coreg.geo.reasons`).
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from ..errors import TooFewGCPsError
from .fitting import block_cells, block_size, check_lattice, fit_kind, n_params
from .gcps import GCPSet
from .reasons import Reason

__all__ = ["significance", "do_no_harm_evidence", "already_aligned_reason"]


class Thresholds(Protocol):
    """The do-no-harm thresholds (fields of :class:`ufm_coreg.geo.quality.QualityConfig`)."""

    significance_z: float
    significance_alpha: float


def _sandwich_se(T, gcps: GCPSet, q: np.ndarray) -> tuple[np.ndarray, float] | None:
    """``(radial SE at every q, radial SE of the mean over q)`` of the correction ``T(q) - q`` of a
    weighted least-squares shift or polynomial fit, from the GCP residuals: the
    heteroscedasticity-robust (sandwich, HC1) covariance ``(XᵀWX)⁻¹ Xᵀ W diag(r²) W X (XᵀWX)⁻¹ ·
    N / (N - m)`` per axis, propagated to ``q``. It needs no a-priori σ (misweighted GCPs do not make
    it over-confident) but treats GCPs as independent; the block bootstrap covers correlated errors.
    None for the TPS, or when the fit is degenerate."""
    from .transforms import _design

    n = len(gcps)
    if T.kind == "shift":
        x, xq = np.ones((n, 1)), np.ones((len(q), 1))
    elif T.kind in ("affine", "poly2", "poly3") and hasattr(T, "centre"):
        x = _design((gcps.ref_xy - T.centre) / T.scale, T.degree)
        xq = _design((q - T.centre) / T.scale, T.degree)
    else:
        return None
    m = x.shape[1]
    if n <= m or not len(q):
        return None
    w = gcps.weights()
    w = w / w.mean()
    r = T(gcps.ref_xy) - gcps.mov_xy
    try:
        a = np.linalg.inv(x.T @ (w[:, None] * x))
    except np.linalg.LinAlgError:
        return None
    var, var_mean = np.zeros(len(q)), 0.0
    xbar = xq.mean(0)
    for k in range(2):
        meat = x.T @ (((w * r[:, k]) ** 2)[:, None] * x) * (n / (n - m))
        cov = a @ meat @ a
        var += np.einsum("ij,jk,ik->i", xq, cov, xq)
        var_mean += float(xbar @ cov @ xbar)
    return np.sqrt(np.maximum(var, 0.0)), math.sqrt(max(var_mean, 0.0))


def _tps_opts(T) -> dict | None:
    if T.kind != "tps":
        return None
    return {"smoothing": float(getattr(T, "smoothing", 0.0)) or "auto", "max_points": 100}


def _block_bootstrap(T, gcps: GCPSet, q: np.ndarray, bootstrap: int, seed: int = 0,
                     block_px: float | None = None) -> tuple[np.ndarray, float] | None:
    """Spatial block bootstrap of the correction field of ``T``'s kind at ``q``: cells of
    ``block_px`` (default :func:`~ufm_coreg.geo.fitting.block_size`) drawn with replacement (points when all GCPs share
    one cell), the kind refitted on each resample. Returns ``(fields (B, M, 2), block_px)`` or None
    with fewer than 5 usable replicates (TPS: replicates capped at 6, 4 needed)."""
    n = len(gcps)
    if n < 3 or not len(q) or bootstrap <= 0:
        return None
    block_px = float(block_px or block_size(gcps.ref_xy))
    cells = block_cells(gcps.ref_xy, block_px)
    n_cells = int(cells.max()) + 1
    members = [np.flatnonzero(cells == c) for c in range(n_cells)]
    rng = np.random.default_rng(seed)
    tps = T.kind == "tps"
    reps = min(int(bootstrap), 6) if tps else int(bootstrap)
    w = gcps.weights()
    fields = []
    for _ in range(reps):
        pick = rng.integers(0, n_cells, n_cells) if n_cells > 1 else None
        idx = np.concatenate([members[c] for c in pick]) if pick is not None else rng.integers(0, n, n)
        try:
            t = fit_kind(T.kind, gcps.ref_xy[idx], gcps.mov_xy[idx], w[idx], _tps_opts(T))
        except (TooFewGCPsError, np.linalg.LinAlgError, ValueError):
            continue
        fields.append(t(q) - q)
    if len(fields) < (4 if tps else 5):
        return None
    return np.stack(fields), block_px


def significance(T, gcps: GCPSet, valid: np.ndarray, factor: float, bootstrap: int = 100, seed: int = 0,
                 block_px: float | None = None) -> dict:
    """Is the fitted correction different from doing nothing, given its measured uncertainty?

    **Check points** ``q``: a 21×21 lattice over the valid overlap, kept where GCPs support it
    (within ``support_px`` of a GCP: twice the median GCP spacing, at least 32 px).
    ``correction_rms_px`` is the RMS of the correction ``T(q) - q`` there; ``unsupported_fraction`` the
    share of the overlap farther from every GCP and ``extrapolated_max_px`` the largest correction
    there (a polynomial between two strips of clear ground can invent a large one).

    **Standard error** of the correction at every check point (radial, px), the larger of:

    - a spatial block bootstrap: cells of ``block_px`` (the GCPs' extent / 4, 16-128 px) resampled
      with replacement, the model refitted (``bootstrap`` replicates; TPS: at most 6). GCP errors are
      correlated within a cell (one cloud, one field, overlapping correlation patches), so this is the
      honest one when the apparent motion follows the content;
    - the sandwich covariance of the least-squares fit from the GCP residuals (:func:`_sandwich_se`;
      shift and polynomials), which holds when the bootstrap has few cells to draw from.

    ``se_rms_px`` is their RMS over the check points and ``z_rms = correction_rms_px / se_rms_px``:
    about 1 when the true correction is zero (the fitted field is then pure estimation noise), large
    for a real one. ``z_mean = |mean correction| / se_mean_px`` tests the shift part alone (its
    standard error the same way, from the replicates' mean corrections and the sandwich): a real shift
    stays measurable when the model's higher-order detail is not (a poly3 on two strips of GCPs).
    ``z_max`` (the largest pointwise ratio) is reported but not used: a maximum over hundreds of
    correlated points finds "3 standard errors" somewhere in noise.

    F test: ``F = ((RSS0 - RSS1) / p) / (RSS1 / (2N - p))`` with RSS0 = Σ w |mov - ref|² (identity),
    RSS1 = Σ w |T(ref) - mov|², weights normalised to mean 1, p = the model's parameters (TPS: twice
    its effective degrees of freedom); it treats GCPs as independent and is a necessary condition only.

    Returns ``{"f_stat", "p_value", "dof", "correction_rms_px", "correction_max_px", "correction_mean_px",
    "correction_rms_all_px", "unsupported_fraction", "extrapolated_max_px", "support_px", "n_check",
    "se_rms_px", "se_bootstrap_rms_px", "se_sandwich_rms_px", "z_rms", "se_mean_px", "z_mean", "z_max",
    "bootstrap", "block_px", "sigma_point_px"}`` (standard errors and z None when none could be measured).
    """
    from scipy import stats

    n = len(gcps)
    q = check_lattice(valid, factor)
    corr = T(q) - q
    mag = np.hypot(corr[:, 0], corr[:, 1])
    supported = np.ones(len(q), bool)
    support_px = None
    if n >= 2:
        from scipy.spatial import cKDTree

        tree = cKDTree(gcps.ref_xy)
        spacing = float(np.median(tree.query(gcps.ref_xy, k=2)[0][:, 1]))
        support_px = max(32.0, 2.0 * spacing)
        supported = tree.query(q, k=1)[0] <= support_px
        if not supported.any():
            supported[:] = True
    ms = mag[supported]
    out = {"correction_rms_px": float(np.sqrt((ms ** 2).mean())), "correction_max_px": float(ms.max()),
           "correction_mean_px": corr[supported].mean(0).tolist(),
           "correction_rms_all_px": float(np.sqrt((mag ** 2).mean())),
           "unsupported_fraction": round(float(1.0 - supported.mean()), 4),
           "extrapolated_max_px": float(mag[~supported].max()) if (~supported).any() else 0.0,
           "support_px": support_px, "n_check": int(supported.sum()), "f_stat": None, "p_value": None,
           "dof": None, "se_rms_px": None, "se_bootstrap_rms_px": None, "se_sandwich_rms_px": None,
           "z_rms": None, "se_mean_px": None, "z_mean": None, "z_max": None, "bootstrap": 0, "block_px": None,
           "sigma_point_px": None}
    if n == 0:
        return out
    w = gcps.weights()
    w = w / w.mean()
    d = gcps.mov_xy - gcps.ref_xy
    r = T(gcps.ref_xy) - gcps.mov_xy
    rss0 = float((w * (d ** 2).sum(1)).sum())
    rss1 = float((w * (r ** 2).sum(1)).sum())
    p = n_params(T)
    dof2 = 2.0 * n - p
    out["sigma_point_px"] = float(1.4826 * np.median(np.abs(r))) if n else None
    if dof2 >= 1 and p > 0:
        s2 = max(rss1 / dof2, 1e-12)
        f = max(rss0 - rss1, 0.0) / p / s2
        out.update(f_stat=float(f), p_value=float(stats.f.sf(f, p, dof2)), dof=[float(p), float(dof2)])
    se_boot = se_boot_mean = None
    boot = _block_bootstrap(T, gcps, q[supported], bootstrap, seed, block_px)
    if boot is not None:
        fs, block = boot  # (B, M, 2)
        se_boot = np.sqrt(fs.var(axis=0, ddof=1).sum(axis=1))  # radial SE per check point
        se_boot_mean = float(np.sqrt(fs.mean(axis=1).var(axis=0, ddof=1).sum()))  # of the mean correction
        out.update(se_bootstrap_rms_px=float(np.sqrt((se_boot ** 2).mean())), bootstrap=len(fs), block_px=block)
    sand = _sandwich_se(T, gcps, q[supported])
    if sand is not None:
        out["se_sandwich_rms_px"] = float(np.sqrt((sand[0] ** 2).mean()))
    parts = [s for s in (se_boot, None if sand is None else sand[0]) if s is not None]
    if parts:
        se = np.max(np.stack(parts), axis=0)
        out["se_rms_px"] = float(np.sqrt((se ** 2).mean()))
        out["z_rms"] = float(out["correction_rms_px"] / max(out["se_rms_px"], 1e-9))
        out["z_max"] = float((ms / np.maximum(se, 1e-9)).max())
        se_mean = max(se_boot_mean or 0.0, 0.0 if sand is None else sand[1])
        out["se_mean_px"] = float(se_mean)
        out["z_mean"] = float(np.hypot(*out["correction_mean_px"]) / max(se_mean, 1e-9))
    return out


def do_no_harm_evidence(sig: dict, cfg: Thresholds, floor: float) -> dict:
    """The numbers of the "already aligned" decision (:func:`ufm_coreg.geo.quality.assess`): the fitted
    correction is applied only when all three hold:

    - ``measured``: it is larger than its measured uncertainty, ``z_rms`` or ``z_mean`` ≥
      ``significance_z`` (:func:`significance`; None when no standard error could be measured);
    - ``f_test_passed``: the F test against the identity gives p < ``significance_alpha`` (None: untested);
    - not ``below_minimum``: its RMS at the check points reaches ``min_correction_px`` (``floor``).

    ``uncertainty_px`` = ``significance_z × se_rms_px``: the smallest field RMS these GCPs could tell
    from zero; ``decided_by`` names what kept the identity (``"uncertainty"``, ``"f_test"``,
    ``"min_correction"``, first one that applies) or is None when the correction passes."""
    rms, se = sig.get("correction_rms_px"), sig.get("se_rms_px")
    z = float(cfg.significance_z)
    zr, zm = sig.get("z_rms"), sig.get("z_mean")
    measured = None if zr is None and zm is None else bool(max(zr or 0.0, zm or 0.0) >= z)
    p = sig.get("p_value")
    f_ok = None if p is None else bool(p < cfg.significance_alpha)
    below = rms is not None and rms < floor
    decided = ("uncertainty" if measured is False else "f_test" if f_ok is False else
               "min_correction" if below else None)
    return {"correction_rms_px": rms,
            "correction_mean_px": None if rms is None else float(np.hypot(*sig["correction_mean_px"])),
            "se_rms_px": se, "se_mean_px": sig.get("se_mean_px"), "z_rms": zr, "z_mean": zm,
            "significance_z": z, "uncertainty_px": None if se is None else float(z * se), "measured": measured,
            "p_value": p, "f_test_passed": f_ok, "min_correction_px": float(floor), "below_minimum": bool(below),
            "decided_by": decided}


def already_aligned_reason(sig: dict, harm: dict, cfg: Thresholds, floor: float) -> Reason | None:
    """The reason of an "already aligned" verdict (code ``already_aligned``), from :func:`significance`
    and :func:`do_no_harm_evidence`, or None when the correction passes. Its data: ``decided_by`` and
    ``because``, the parts that kept the identity (``correction_not_significant``,
    ``correction_not_measured``, ``correction_below_minimum``, each with its numbers)."""
    why = []
    rms = sig.get("correction_rms_px")
    if harm["f_test_passed"] is False:
        why.append(Reason("correction_not_significant",
                          f"the fitted correction is not significant (F test p = {sig['p_value']:.3g} ≥ "
                          f"{cfg.significance_alpha:g})", p_value=sig["p_value"], alpha=float(cfg.significance_alpha)))
    if harm["measured"] is False:
        mean = float(np.hypot(*sig["correction_mean_px"]))
        why.append(Reason("correction_not_measured",
                          f"the fitted correction, {rms:.3f} px RMS at {sig['n_check']} check points (mean "
                          f"{mean:.3f} px), is within {cfg.significance_z:g} standard "
                          f"errors of zero (SE {sig['se_rms_px']:.3f} px RMS, z = {sig['z_rms']:.2f}; mean: SE "
                          f"{sig['se_mean_px']:.3f} px, z = {sig['z_mean']:.2f}): the GCPs do not measure it",
                          correction_rms_px=rms, correction_mean_px=mean, n_check=sig["n_check"],
                          se_rms_px=sig["se_rms_px"], z_rms=sig["z_rms"], se_mean_px=sig["se_mean_px"],
                          z_mean=sig["z_mean"], significance_z=float(cfg.significance_z)))
    if harm["below_minimum"]:
        why.append(Reason("correction_below_minimum",
                          f"the fitted correction, {rms:.3f} px RMS where GCPs support it, is below "
                          f"the {floor:g} px minimum correction of this modality pair (the systematic floor, "
                          "min_correction_px)", correction_rms_px=rms, minimum_px=float(floor)))
    if not why:
        return None
    return Reason("already_aligned", "already aligned: " + "; ".join(why) + "; the identity is applied",
                  decided_by=harm["decided_by"], because=[r.to_dict() for r in why])
