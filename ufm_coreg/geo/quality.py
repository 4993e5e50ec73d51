"""The quality verdict of a run: ``aligned``, ``aligned-with-warnings`` or ``refused``, with its evidence.

A co-registration tool whose "aligned" can be believed must refuse when the evidence is weak and
must not invent motion when the images already agree. The verdict rests on measurements (every
threshold is a :class:`QualityConfig` field, documented with its measurements in docs/trust.md):

- **independent GCPs**: near-identical GCPs (reference positions within ``duplicate_radius_px``,
  typically one feature seen by overlapping tiles) count once (:func:`independent_gcps`); fewer than
  ``min_independent_gcps`` is a refusal.
- **held-out residuals**: spatial-block cross-validation of the chosen transform kind (cells of the
  reference work grid assigned to 5 folds; each fold predicted by a fit to the others), so a spline
  that follows a local cluster of wrong points is caught by its neighbours (:func:`cross_validate`).
- **inliers**: the share of the matcher's raw matches that survive every filter.
- **spatial coverage**: convex hull of the GCPs as a share of the valid overlap, GCPs per quadrant.
- **agreement between tiles**: each tile's median residual against the global fit.
- **significance** (:func:`ufm_coreg.geo.significance.significance`): the correction field
  ``T(q) - q`` at check points ``q`` (a lattice over the valid overlap, where GCPs support it)
  against its measured standard error: a spatial block bootstrap (cells of GCPs resampled, the
  model refitted: errors that are correlated over a cloud or a field count as one) and, for the
  polynomial kinds, the heteroscedasticity-robust (sandwich) covariance of the least-squares fit
  from the GCP residuals; the larger of the two per check point. The correction is applied only
  when it is *measured* (its RMS over the check points, or its mean, reaches ``significance_z``
  standard errors), an F test against the identity gives p < ``significance_alpha``, and its RMS
  reaches ``min_correction_px``; otherwise the run is **already aligned** and the identity is
  applied (do no harm: no correction smaller than its measured uncertainty). ``min_correction_px``
  is the documented, settable minimum: the systematic band-to-band error that the GCPs of one pair
  cannot measure (:func:`systematic_floor`).
- **plausibility** (:func:`plausibility`): a model that mirrors the image, or rotates / scales it
  beyond ``max_rotation_deg`` / ``max_scale_change``, is a refusal (wrong matches between georeferenced
  rasters, e.g. a rotated or flipped image).
- **image similarity** after versus before the warp, on a few sampled tiles
  (:func:`ufm_coreg.geo.similarity.similarity_change`):
  NCC of intensities for same-modality pairs, gradient-orientation agreement (sign-invariant
  ``Σ Re(g0² ḡ1²) / Σ |g0|²|g1|²`` of complex gradients ``g = gx + i·gy``) otherwise. A correction of
  ``similarity_min_shift_px`` or more that makes the images less similar is a refusal.
- **content check** (:func:`content_check`): on windows of the same tiles (about 128² pixels of the
  coarser raster, :func:`ufm_coreg.geo.similarity.content_window_px`), the
  gradient-orientation similarity of the warp moved by every integer offset around it
  (:func:`ufm_coreg.geo.similarity.window_peaks`). Windows whose content is aligned at a distinct
  peak ``contradiction_offset_px`` or more away from the warp contradict it: GCPs that agree with
  each other but follow something else (cloud texture), bridged by a model. At least
  ``max_contradicted_share`` of the windows (and two) is a refusal; one is a warning. The
  similarity gain cannot see this when the input itself is misaligned.

Per-GCP uncertainty (:func:`gcp_sigma`): the a-priori variance ``sigma2 / confidence`` of each GCP
(the matcher's fine-level variance and confidence, the inverse of the fit weight), scaled by the
variance factor of the fit residuals, exported as ``sigma_px`` (one axis, work pixels).

Failures are made actionable: :func:`tile_map` writes where matching worked (GeoJSON, one polygon
per tile) and :func:`suggest` names the next step.

Every refusal, warning and suggestion is a :class:`~ufm_coreg.geo.reasons.Reason`: the message users
read, with a stable code and the numbers behind it (docs/trust.md, "Codes for scripts"). The shared
fitting helpers (refits by kind, spatial blocks, check-point lattices) are :mod:`ufm_coreg.geo.fitting`.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from ..errors import ConfigError, TooFewGCPsError
from ..modalities import modalities_with
from .gcps import SIGMA2_FLOOR, GCPSet
from .fitting import block_cells, block_size, check_lattice, fit_kind, n_params
from .reasons import Reason, codes_of
from .significance import already_aligned_reason, do_no_harm_evidence, significance  # noqa: F401 (re-exported)
from .similarity import image_similarity, similarity_change, similarity_kind  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

__all__ = [
    "STATUSES",
    "QualityConfig",
    "Verdict",
    "independent_gcps",
    "cross_validate",
    "coverage_evidence",
    "tile_agreement",
    "significance",
    "plausibility",
    "image_similarity",
    "similarity_change",
    "gcp_sigma",
    "systematic_floor",
    "do_no_harm_evidence",
    "assess",
    "refused_verdict",
    "similarity_kind",
    "content_check",
    "suggest",
    "tile_map",
    "write_tile_map",
]

STATUSES = ("aligned", "aligned-with-warnings", "refused")
_SIM_KINDS = ("auto", "ncc", "gradient", "orientation", "none")
#: optical-family modalities: band-to-band pairs among them share geometry and most edges
_OPTICAL_FAMILY = modalities_with("optical_family")
def _num(name, v, lo=0.0, allow_none=False, integer=False):
    if v is None and allow_none:
        return
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v) and v >= lo
    if integer:
        ok = ok and float(v).is_integer()
    if not ok:
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"quality option {name} must be {kind} ≥ {lo:g}, got {v!r}")


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the verdict (docs/trust.md gives the measurements behind each default).

    min_quality: the lowest verdict whose result is written: ``aligned-with-warnings`` (default) or
        ``aligned`` (``--strict``: any warning refuses). force: write even when refused (the verdict
        and the exit code still say ``refused``).
    do_no_harm: apply the identity when the correction is not significant ("already aligned").
    duplicate_radius_px: GCPs whose reference positions are closer count once.
    min_independent_gcps / warn_independent_gcps: refuse below / warn below this many independent GCPs.
    max_cv_rmse_px / warn_cv_rmse_px: refuse / warn above this held-out (block CV) RMSE (work px).
    min_inlier_ratio / warn_inlier_ratio: refuse / warn below this share of raw matches kept.
    min_hull_fraction / warn_hull_fraction: refuse (non-shift models) / warn below this convex-hull
        share of the valid overlap.
    max_tile_disagreement_px: warn when a tile's median residual exceeds this.
    significance_alpha: the F test's level (the fitted model against the identity).
    significance_z: the correction's RMS over the check points (or its mean) must reach this many of
        its standard errors (block bootstrap or sandwich, the larger) to be applied.
    min_correction_px: the settable minimum: corrections whose RMS over the check points is below
        this are not applied however significant; None = by modality pair (:func:`systematic_floor`:
        0.35 between optical-family bands, 0.5 when SAR, thermal or other modalities are involved).
    similarity: ``auto`` | ``ncc`` | ``gradient`` | ``orientation`` | ``none``; similarity_tiles: tiles
        sampled; similarity_tol: largest tolerated drop; similarity_min_shift_px: smallest mean
        correction the similarity test judges; min_similarity: warn below this after the warp.
    contradiction_offset_px / contradiction_gain / contradiction_z / max_contradicted_share: the
        content check (:func:`content_check`): a window of a sampled tile contradicts the warp when
        the warp moved by ``contradiction_offset_px`` or more reaches a gradient-orientation
        similarity higher by ``contradiction_gain`` or more, at a distinct peak (``contradiction_z``
        robust standard deviations above the window's similarity surface, inside the search);
        refuse when contradicted windows are at least ``max_contradicted_share`` of the judged ones
        (and at least two), warn for one.
    max_rotation_deg / max_scale_change: refuse a model that rotates the image by more than this
        or scales it by more than this fraction anywhere, or mirrors it (implausible between
        georeferenced rasters: such fits come from wrong matches).
    bootstrap: bootstrap replicates for the standard error of the correction (0 = off; TPS: at most 6).
    """

    min_quality: str = "aligned-with-warnings"
    force: bool = False
    do_no_harm: bool = True
    duplicate_radius_px: float = 1.0
    min_independent_gcps: int = 6
    warn_independent_gcps: int = 12
    max_cv_rmse_px: float = 2.0
    warn_cv_rmse_px: float = 1.0
    min_inlier_ratio: float = 0.05
    warn_inlier_ratio: float = 0.2
    min_hull_fraction: float = 0.01
    warn_hull_fraction: float = 0.1
    max_tile_disagreement_px: float = 1.0
    significance_alpha: float = 0.001
    significance_z: float = 3.0
    min_correction_px: float | None = None
    similarity: str = "auto"
    similarity_tiles: int = 4
    similarity_tol: float = 0.005
    similarity_min_shift_px: float = 0.5
    min_similarity: float = 0.02
    contradiction_offset_px: float = 3.0
    contradiction_gain: float = 0.1
    contradiction_z: float = 5.0
    max_contradicted_share: float = 0.15
    max_rotation_deg: float = 10.0
    max_scale_change: float = 0.2
    bootstrap: int = 100

    def __post_init__(self):
        if self.min_quality not in ("aligned", "aligned-with-warnings"):
            raise ConfigError(f"min_quality must be 'aligned' or 'aligned-with-warnings', got {self.min_quality!r}")
        if self.similarity not in _SIM_KINDS:
            raise ConfigError(f"similarity must be one of {', '.join(_SIM_KINDS)}, got {self.similarity!r}")
        for name in ("duplicate_radius_px", "max_cv_rmse_px", "warn_cv_rmse_px", "min_inlier_ratio",
                     "warn_inlier_ratio", "min_hull_fraction", "warn_hull_fraction", "max_tile_disagreement_px",
                     "similarity_tol", "similarity_min_shift_px", "min_similarity", "max_rotation_deg",
                     "max_scale_change", "significance_z", "contradiction_offset_px", "contradiction_gain",
                     "contradiction_z", "max_contradicted_share"):
            _num(name, getattr(self, name))
        _num("min_correction_px", self.min_correction_px, allow_none=True)
        for name in ("min_independent_gcps", "warn_independent_gcps", "similarity_tiles", "bootstrap"):
            _num(name, getattr(self, name), integer=True)
        if not (0 < self.significance_alpha < 1):
            raise ConfigError(f"significance_alpha must be in (0, 1), got {self.significance_alpha!r}")
        for name in ("force", "do_no_harm"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"quality option {name} must be true or false, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Verdict:
    """status (one of :data:`STATUSES`), reasons (why refused, or why "already aligned"), warnings,
    evidence (the measurements), already_aligned, applied (``fitted`` | ``identity`` | ``none``),
    suggestions (next steps)."""

    status: str
    reasons: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    evidence: dict = field(default_factory=dict)
    already_aligned: bool = False
    applied: str = "fitted"
    suggestions: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"status": self.status, "reasons": list(self.reasons), "warnings": list(self.warnings),
                "reason_codes": codes_of(self.reasons), "warning_codes": codes_of(self.warnings),
                "already_aligned": self.already_aligned, "applied": self.applied,
                "suggestions": list(self.suggestions), "suggestion_codes": codes_of(self.suggestions),
                "evidence": self.evidence}


# --------------------------------------------------------------------------------------------------
# evidence
# --------------------------------------------------------------------------------------------------


def independent_gcps(gcps: GCPSet, radius_px: float = 1.0) -> tuple[GCPSet, dict]:
    """Merge near-identical GCPs: points whose reference positions lie within ``radius_px`` of each
    other (transitively) form one feature, represented by its highest-weight point.

    Returns ``(independent set, info)`` with info = ``{"name", "n_in", "n_out", "radius_px",
    "n_clusters_merged"}``.
    """
    n = len(gcps)
    info = {"name": "de-duplication", "n_in": n, "n_out": n, "in": n, "out": n, "radius_px": float(radius_px),
            "n_clusters_merged": 0}
    if n < 2 or radius_px <= 0:
        return gcps, info
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(gcps.ref_xy).query_pairs(float(radius_px), output_type="ndarray")
    if not len(pairs):
        return gcps, info
    adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    ncomp, label = connected_components(adj, directed=False)
    score = gcps.weights()
    order = np.lexsort((np.arange(n), -score, label))
    first = np.ones(n, bool)
    first[1:] = label[order][1:] != label[order][:-1]
    keep = np.zeros(n, bool)
    keep[order[first]] = True
    sizes = np.bincount(label)
    info.update(n_out=int(keep.sum()), out=int(keep.sum()), n_clusters_merged=int((sizes > 1).sum()))
    return gcps.subset(keep), info


def cross_validate(kind: str, gcps: GCPSet, folds: int = 5, seed: int = 0, block_px: float | None = None,
                   tps_opts: dict | None = None) -> dict:
    """Held-out residuals of ``kind`` by spatial-block K-fold cross-validation.

    Cells of ``block_px`` (default: the GCPs' extent / 4, within 16-128 px) are assigned to ``folds``
    folds (deterministic permutation from ``seed``); each fold is predicted by a fit to the others.
    Returns ``{"kind", "rmse_px", "median_px", "p90_px", "n", "n_predicted", "folds", "block_px",
    "residuals"}`` (residuals: (N, 2) array, NaN where a fold could not be fitted).
    """
    n = len(gcps)
    block_px = block_px or block_size(gcps.ref_xy)
    out = {"kind": kind, "rmse_px": None, "median_px": None, "p90_px": None, "n": n, "n_predicted": 0,
           "folds": 0, "block_px": float(block_px), "residuals": np.full((n, 2), np.nan)}
    if n < 3:
        return out
    cells = block_cells(gcps.ref_xy, block_px)
    n_cells = int(cells.max()) + 1
    k = int(min(folds, n_cells))
    if k < 2:  # one cell: fall back to point folds
        cells, n_cells = np.arange(n), n
        k = int(min(folds, n))
    perm = np.random.default_rng(seed).permutation(n_cells)
    fold_of_cell = np.empty(n_cells, np.int64)
    fold_of_cell[perm] = np.arange(n_cells) % k
    fold = fold_of_cell[cells]
    w = gcps.weights()
    res = np.full((n, 2), np.nan)
    for f in range(k):
        test = fold == f
        try:
            t = fit_kind(kind, gcps.ref_xy[~test], gcps.mov_xy[~test], w[~test], tps_opts)
        except (TooFewGCPsError, np.linalg.LinAlgError):
            continue
        res[test] = t(gcps.ref_xy[test]) - gcps.mov_xy[test]
    ok = np.isfinite(res).all(1)
    out.update(residuals=res, folds=k, n_predicted=int(ok.sum()))
    if ok.any():
        r = np.hypot(res[ok, 0], res[ok, 1])
        out.update(rmse_px=float(np.sqrt((r ** 2).mean())), median_px=float(np.median(r)),
                   p90_px=float(np.percentile(r, 90)))
    return out


def coverage_evidence(ref_xy: np.ndarray, valid: np.ndarray, factor: float) -> dict:
    """Convex-hull share of the valid overlap and GCP counts per quadrant.

    valid: (h, w) bool validity of the overlap on a coarse grid, ``factor`` work px per cell.
    Quadrants split the valid overlap's bounding box at its centre (``nw``, ``ne``, ``sw``, ``se``).
    """
    valid = np.asarray(valid, bool)
    area = float(valid.sum()) * factor * factor
    rows, cols = np.nonzero(valid)
    if not len(rows):
        return {"hull_fraction": 0.0, "quadrants": {}, "valid_area_px": 0.0, "empty_quadrants": []}
    x0, x1 = cols.min() * factor, (cols.max() + 1) * factor
    y0, y1 = rows.min() * factor, (rows.max() + 1) * factor
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    xy = np.asarray(ref_xy, float).reshape(-1, 2)
    hull = 0.0
    if len(xy) >= 3:
        from shapely.geometry import MultiPoint

        hull = float(MultiPoint([tuple(p) for p in xy]).convex_hull.area)
    east, south = xy[:, 0] >= cx, xy[:, 1] >= cy
    quads = {"nw": int((~east & ~south).sum()), "ne": int((east & ~south).sum()),
             "sw": int((~east & south).sum()), "se": int((east & south).sum())}
    # a quadrant counts as empty only where the overlap has valid pixels in it
    qvalid = {}
    h, w = valid.shape
    ci, ri = int(round(cx / factor)), int(round(cy / factor))
    qvalid["nw"] = valid[:ri, :ci].any()
    qvalid["ne"] = valid[:ri, ci:].any()
    qvalid["sw"] = valid[ri:, :ci].any()
    qvalid["se"] = valid[ri:, ci:].any()
    empty = [q for q, c in quads.items() if c == 0 and qvalid[q]]
    return {"hull_fraction": round(min(1.0, hull / area) if area else 0.0, 4), "quadrants": quads,
            "valid_area_px": area, "empty_quadrants": empty}


def tile_agreement(T, gcps: GCPSet, min_points: int = 3) -> dict:
    """Each tile's median residual ``T(ref) - mov`` (tiles with ≥ ``min_points`` GCPs).

    Returns ``{"n_tiles", "max_px", "rms_px", "per_tile": {tile_id: [dx, dy]}, "worst_tile"}``.
    """
    res = T(gcps.ref_xy) - gcps.mov_xy if len(gcps) else np.zeros((0, 2))
    per = {}
    for t in np.unique(gcps.tile_id):
        sel = gcps.tile_id == t
        if sel.sum() >= min_points:
            per[int(t)] = np.median(res[sel], axis=0)
    if not per:
        return {"n_tiles": 0, "max_px": None, "rms_px": None, "per_tile": {}, "worst_tile": None}
    mags = {t: float(np.hypot(*v)) for t, v in per.items()}
    worst = max(mags, key=mags.get)
    return {"n_tiles": len(per), "max_px": mags[worst], "rms_px": float(np.sqrt(np.mean(np.square(list(mags.values()))))),
            "per_tile": {str(t): [float(v[0]), float(v[1])] for t, v in per.items()}, "worst_tile": worst}


def plausibility(T, valid: np.ndarray, factor: float, expected_rotation_deg: float = 0.0) -> dict:
    """The local linear part of ``T`` on a lattice over the valid overlap (central differences):
    ``{"max_rotation_deg", "min_scale", "max_scale", "mirrored"}``. Between georeferenced rasters a
    correction is a shift plus small distortions; large rotations, scale changes or a mirror mean
    the GCPs follow something else (a rotated or flipped image, repeated structures). The rotation
    is measured from ``expected_rotation_deg`` (the one the rotation search found, :mod:`ufm_coreg.rotation`)."""
    q = check_lattice(valid, factor, 11)
    h = 1.0
    jx = (T(q + [h, 0]) - T(q - [h, 0])) / (2 * h)  # d T / dx: (N, 2)
    jy = (T(q + [0, h]) - T(q - [0, h])) / (2 * h)
    a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
    det = a * d - b * c
    rot = (np.degrees(np.arctan2(c - b, a + d)) - expected_rotation_deg + 180.0) % 360.0 - 180.0
    scale = np.sqrt(np.abs(det))
    return {"max_rotation_deg": float(np.abs(rot).max()), "min_scale": float(scale.min()),
            "max_scale": float(scale.max()), "mirrored": bool((det <= 0).any())}


def systematic_floor(modalities: Sequence[str]) -> float:
    """The smallest correction worth applying (RMS over the overlap, work px): 0.35 when both
    sides are optical-family bands (optical, NIR, SWIR, infrared, whatever the pair), 0.5 otherwise
    (SAR, thermal, maps, ...). Same-grid real band pairs, whose truth is the identity, showed apparent
    corrections up to 0.31 px (Landsat-8 red vs NIR, consistent over the band triangle: content, not
    geometry) and 0.21 px RMS (Sentinel-2 B8A vs B11); modality guesses from file names are often
    wrong (Landsat B5 is NIR, Sentinel-2 B5 red edge), so the floor does not trust "same modality"."""
    a, b = (tuple(modalities) + ("optical", "optical"))[:2]
    if a in _OPTICAL_FAMILY and b in _OPTICAL_FAMILY:
        return 0.35
    return 0.5


# --------------------------------------------------------------------------------------------------
# per-GCP uncertainty
# --------------------------------------------------------------------------------------------------


def gcp_sigma(T, gcps: GCPSet) -> tuple[np.ndarray, float]:
    """``(sigma_px (N,), variance_factor)``: per-axis positional uncertainty of every GCP.

    A-priori variance ``v_i = max(sigma2_i, SIGMA2_FLOOR) / confidence_i`` (the inverse of the fit
    weight); the variance factor ``f = Σ |r_i|² / v_i / (2N - p)`` of the fit residuals r rescales
    it: ``sigma_i = sqrt(f · v_i)``. ``f`` ≈ 1 when the matcher's σ² is calibrated.
    """
    n = len(gcps)
    if n == 0:
        return np.zeros(0), float("nan")
    v = np.maximum(gcps.sigma2, SIGMA2_FLOOR) / np.maximum(gcps.confidence, 1e-6)
    r = T(gcps.ref_xy) - gcps.mov_xy
    dof = max(2.0 * n - n_params(T), 1.0)
    f = float(((r ** 2).sum(1) / v).sum() / dof)
    return np.sqrt(max(f, 1e-12) * v), f


# --------------------------------------------------------------------------------------------------
# the verdict
# --------------------------------------------------------------------------------------------------


def _summarise_similarity(items: Sequence[dict] | None) -> dict | None:
    items = [s for s in (items or []) if s]
    if not items:
        return None
    wts = np.array([s["n_px"] for s in items], float)
    mean = lambda k: float(np.average([s[k] for s in items], weights=wts))  # noqa: E731
    return {"kind": items[0]["kind"], "before": mean("before"), "after": mean("after"), "gain": mean("gain"),
            "mean_correction_px": mean("mean_correction_px"), "n_tiles": len(items), "n_px": int(wts.sum()),
            "per_tile": [{k: s[k] for k in ("tile_id", "before", "after", "gain") if k in s} for s in items]}


def content_check(items: Sequence[dict] | None, cfg: QualityConfig) -> dict | None:
    """Does the image content agree with the warp where the similarity tiles were sampled?

    ``items``: :func:`similarity_change` results with ``"windows"`` (:func:`window_peaks`: per window
    of about 128² px, the gradient-orientation similarity of the warp and of the warp moved by every
    integer offset within the search radius). A window is *judged* when a quarter of its pixels are
    valid, and *contradicts* the warp when an offset of ``contradiction_offset_px`` or more reaches a
    similarity higher by ``contradiction_gain`` or more, and that offset is a located, distinct peak
    (inside the search, ``peak_z`` ≥ ``contradiction_z``: a window whose content changed between the
    dates, or that holds one straight edge, has a flat or ridged surface whose maximum means
    nothing). There the GCPs followed something other than the content that dominates the images
    (cloud texture above the ground, a repeated pattern, wrong matches that agree with each other),
    and a model that bridges such groups is wrong there. The similarity gain against the unwarped
    input cannot see this when the input is misaligned too.
    Returns ``{"n_windows", "n_contradicted", "share", "contradicted": [...worst 8], "search_px"}``
    or None without windows.
    """
    wins = [w for s in (items or []) if s for w in (s.get("windows") or [])]
    if not wins:
        return None
    judged = [w for w in wins if w["n_px"] >= 0.25 * w["window"][2] * w["window"][3]]
    bad = [w for w in judged if w["distance_px"] >= cfg.contradiction_offset_px and not w["on_border"]
           and w["peak_z"] >= cfg.contradiction_z and w["best"] - w["at_warp"] >= cfg.contradiction_gain]
    bad.sort(key=lambda w: w["best"] - w["at_warp"], reverse=True)
    keep = ("window", "offset_px", "at_warp", "best", "peak_z")
    return {"n_windows": len(judged), "n_contradicted": len(bad),
            "share": round(len(bad) / len(judged), 4) if judged else 0.0,
            "contradicted": [{k: w[k] for k in keep} for w in bad[:8]],
            "search_px": max(int(w["search_px"]) for w in wins)}


#: filter stages that remove *wrong* matches; thinning, the fit cap, duplicate merging and masking
#: remove good points too and must not count against the inlier ratio
OUTLIER_STAGES = ("confidence", "tile consistency", "global model", "neighbour consistency", "model rejection")


def outlier_survival(stages: Sequence[dict]) -> float | None:
    """Share of matches that survive the outlier stages: the product of each stage's out/in ratio.

    A product of ratios (not final / raw) so that thinning and capping, which run between the outlier
    stages, do not make a dense, correct scene look like one whose matches are mostly wrong.
    """
    ratio, seen = 1.0, False
    for st in stages:
        if st.get("name") not in OUTLIER_STAGES:
            continue
        n_in = st.get("n_in", st.get("in"))
        n_out = st.get("n_out", st.get("out"))
        if n_in:
            ratio *= float(n_out) / float(n_in)
            seen = True
    return ratio if seen else None


@dataclass
class _Findings:
    """What the evidence steps of :func:`assess` collect: refusals, warnings, notes (the "already
    aligned" reason) and the evidence itself."""

    refuse: list
    warn: list
    ev: dict
    notes: list = field(default_factory=list)
    already: bool = False


def _count_step(f: _Findings, gcps: GCPSet, cfg: QualityConfig, n_raw: int, dedup: dict | None,
                inlier_ratio: float | None) -> None:
    """Independent GCPs and the inlier ratio."""
    n = len(gcps)
    f.ev["gcps"] = {"n_raw": n_raw, "n_independent": n, "duplicates_merged": (dedup or {}).get("n_in", n) - n,
                    "inlier_ratio": (round(float(inlier_ratio), 4) if inlier_ratio is not None
                                     else round(n / n_raw, 4) if n_raw else None)}
    merged = f.ev["gcps"]["duplicates_merged"]
    if n < cfg.min_independent_gcps:
        f.refuse.append(Reason("few_independent_gcps",
                               f"only {n} independent GCPs (after merging {merged} duplicates), "
                               f"fewer than the {cfg.min_independent_gcps} required",
                               n=n, merged=merged, minimum=int(cfg.min_independent_gcps)))
    elif n < cfg.warn_independent_gcps:
        f.warn.append(Reason("limited_independent_gcps", f"only {n} independent GCPs: the fit rests on little evidence",
                             n=n, recommended=int(cfg.warn_independent_gcps)))
    ratio = f.ev["gcps"]["inlier_ratio"]
    if ratio is not None and n_raw >= 20:
        if ratio < cfg.min_inlier_ratio:
            f.refuse.append(Reason("low_inlier_ratio", f"only {ratio:.1%} of the {n_raw} matches survived filtering "
                                   f"(minimum {cfg.min_inlier_ratio:.0%}): most matches are wrong",
                                   ratio=ratio, n_raw=n_raw, minimum=float(cfg.min_inlier_ratio)))
        elif ratio < cfg.warn_inlier_ratio:
            f.warn.append(Reason("weak_inlier_ratio", f"only {ratio:.1%} of the {n_raw} matches survived filtering",
                                 ratio=ratio, n_raw=n_raw, recommended=float(cfg.warn_inlier_ratio)))


def _held_out_step(f: _Findings, gcps: GCPSet, T, cfg: QualityConfig) -> None:
    """Spatial-block cross-validation of ``T``'s kind (:func:`cross_validate`, at least 3 GCPs)."""
    n = len(gcps)
    if n < 3:
        return
    tps_opts = None
    if T.kind == "tps":
        tps_opts = {"smoothing": float(getattr(T, "smoothing", 0.0)) or "auto", "max_points": 150}
    cv = {k: v for k, v in cross_validate(T.kind, gcps, tps_opts=tps_opts).items() if k != "residuals"}
    cv["identity_rmse_px"] = float(np.sqrt((gcps.displacement() ** 2).sum(1).mean()))
    f.ev["cross_validation"] = cv
    rmse = cv["rmse_px"]
    if rmse is None:
        f.refuse.append(Reason("cross_validation_failed",
                               f"the {T.kind} model could not be cross-validated on {n} GCPs", kind=T.kind, n=n))
    elif rmse > cfg.max_cv_rmse_px:
        f.refuse.append(Reason("held_out_misfit", f"held-out GCPs miss the {T.kind} fit by {rmse:.2f} px RMS "
                               f"(maximum {cfg.max_cv_rmse_px:g} px): the GCPs do not agree on one correction",
                               kind=T.kind, rmse_px=rmse, maximum_px=float(cfg.max_cv_rmse_px)))
    elif rmse > cfg.warn_cv_rmse_px:
        f.warn.append(Reason("held_out_miss", f"held-out GCPs miss the fit by {rmse:.2f} px RMS",
                             rmse_px=rmse, limit_px=float(cfg.warn_cv_rmse_px)))


def _coverage_step(f: _Findings, gcps: GCPSet, T, cfg: QualityConfig, valid: np.ndarray, factor: float) -> None:
    """Convex-hull share of the overlap and empty quadrants (:func:`coverage_evidence`)."""
    cov = coverage_evidence(gcps.ref_xy, valid, factor)
    f.ev["coverage"] = cov
    if len(gcps) < 3:
        return
    hull = cov["hull_fraction"]
    if T.kind != "shift" and hull < cfg.min_hull_fraction:
        f.refuse.append(Reason("small_coverage", f"the GCPs span {hull:.1%} of the overlap, too little for a {T.kind} "
                               f"model (minimum {cfg.min_hull_fraction:.0%})",
                               kind=T.kind, hull_fraction=hull, minimum=float(cfg.min_hull_fraction)))
    elif hull < cfg.warn_hull_fraction:
        f.warn.append(Reason("partial_coverage", f"the GCPs span only {hull:.0%} of the overlap: the correction "
                             "elsewhere is extrapolated", hull_fraction=hull,
                             recommended=float(cfg.warn_hull_fraction)))
    if T.kind != "shift" and cov["empty_quadrants"]:
        f.warn.append(Reason("empty_quadrants", f"no GCP in the {', '.join(cov['empty_quadrants'])} quadrant(s) of "
                             "the overlap", quadrants=list(cov["empty_quadrants"])))


def _plausibility_step(f: _Findings, gcps: GCPSet, T, cfg: QualityConfig, valid: np.ndarray, factor: float,
                       expected_rotation_deg: float) -> None:
    """Mirror, rotation and scale of the model (:func:`plausibility`; not for a shift)."""
    if len(gcps) < 3 or T.kind == "shift":
        return
    pl = plausibility(T, valid, factor, expected_rotation_deg)
    f.ev["plausibility"] = pl
    if pl["mirrored"]:
        f.refuse.append(Reason("mirrored_model", f"the fitted {T.kind} model mirrors the image: the GCPs follow a "
                               "flipped or unrelated image", kind=T.kind))
    elif pl["max_rotation_deg"] > cfg.max_rotation_deg:
        f.refuse.append(Reason("implausible_rotation", f"the fitted {T.kind} model rotates the image by up to "
                               f"{pl['max_rotation_deg']:.1f}° (maximum {cfg.max_rotation_deg:g}°): implausible "
                               "between georeferenced rasters", kind=T.kind, rotation_deg=pl["max_rotation_deg"],
                               maximum_deg=float(cfg.max_rotation_deg)))
    elif max(pl["max_scale"] - 1.0, 1.0 - pl["min_scale"]) > cfg.max_scale_change:
        f.refuse.append(Reason("implausible_scale", f"the fitted {T.kind} model scales the image by "
                               f"{pl['min_scale']:.2f}-{pl['max_scale']:.2f} (maximum change "
                               f"{cfg.max_scale_change:.0%}): implausible between georeferenced rasters",
                               kind=T.kind, min_scale=pl["min_scale"], max_scale=pl["max_scale"],
                               maximum_change=float(cfg.max_scale_change)))


def _tile_step(f: _Findings, T, gcps: GCPSet, cfg: QualityConfig) -> None:
    """Each tile's median residual against the fit (:func:`tile_agreement`)."""
    ta = tile_agreement(T, gcps)
    f.ev["tiles"] = ta
    if ta["n_tiles"] >= 2 and ta["max_px"] is not None and ta["max_px"] > cfg.max_tile_disagreement_px:
        f.warn.append(Reason("tile_disagreement", f"tile {ta['worst_tile']} disagrees with the fit by "
                             f"{ta['max_px']:.2f} px (median residual)", tile=int(ta["worst_tile"]),
                             median_residual_px=ta["max_px"], limit_px=float(cfg.max_tile_disagreement_px)))


def _significance_step(f: _Findings, gcps: GCPSet, T, cfg: QualityConfig, valid: np.ndarray, factor: float,
                       floor: float) -> None:
    """Extrapolation, significance and do no harm (:mod:`ufm_coreg.geo.significance`): sets ``already``."""
    n = len(gcps)
    sig = significance(T, gcps, valid, factor, cfg.bootstrap) if n else {}
    f.ev["significance"] = sig
    if T.kind != "shift" and sig.get("unsupported_fraction", 0) > 0.2 and \
            sig.get("extrapolated_max_px", 0) > max(0.5, 2.0 * sig.get("correction_max_px", 0)):
        f.warn.append(Reason("extrapolated_model", f"the {T.kind} model is extrapolated over "
                             f"{sig['unsupported_fraction']:.0%} of the overlap (no GCP within "
                             f"{sig['support_px']:.0f} px), where it reaches {sig['extrapolated_max_px']:.2f} px "
                             f"against {sig['correction_max_px']:.2f} px near the GCPs", kind=T.kind,
                             unsupported_fraction=sig["unsupported_fraction"], support_px=sig["support_px"],
                             extrapolated_max_px=sig["extrapolated_max_px"],
                             correction_max_px=sig["correction_max_px"]))
    harm = do_no_harm_evidence(sig, cfg, floor)
    f.ev["do_no_harm"] = harm
    if cfg.do_no_harm and n >= cfg.min_independent_gcps and not f.refuse:
        why = already_aligned_reason(sig, harm, cfg, floor)
        if why is not None:
            f.already = True
            f.notes.append(why)


def _similarity_step(f: _Findings, cfg: QualityConfig, similarity: Sequence[dict] | None) -> None:
    """Image similarity after versus before the warp (:func:`_summarise_similarity`)."""
    sim = _summarise_similarity(similarity)
    f.ev["similarity"] = sim
    if sim is None or f.already or f.refuse:
        return
    if sim["mean_correction_px"] >= cfg.similarity_min_shift_px and sim["gain"] < -cfg.similarity_tol:
        f.refuse.append(Reason("similarity_lowered", f"the warp lowers the image similarity ({sim['kind']} "
                               f"{sim['before']:.3f} -> {sim['after']:.3f}): it would misalign the images",
                               kind=sim["kind"], before=sim["before"], after=sim["after"],
                               mean_correction_px=sim["mean_correction_px"]))
    elif sim["after"] < cfg.min_similarity:
        f.warn.append(Reason("low_similarity", f"the images are barely similar after the warp ({sim['kind']} "
                             f"{sim['after']:.3f})", kind=sim["kind"], after=sim["after"],
                             minimum=float(cfg.min_similarity)))


def _content_step(f: _Findings, cfg: QualityConfig, similarity: Sequence[dict] | None) -> None:
    """Windows whose content is aligned elsewhere than the warp (:func:`content_check`)."""
    content = content_check(similarity, cfg)
    f.ev["content"] = content
    if content is None or not content["n_contradicted"] or f.already or f.refuse:
        return
    w0 = content["contradicted"][0]
    where = (f"e.g. the window at column {w0['window'][0]}, row {w0['window'][1]}: moved by "
             f"({w0['offset_px'][0]:+.0f}, {w0['offset_px'][1]:+.0f}) px, orientation similarity "
             f"{w0['at_warp']:.2f} -> {w0['best']:.2f}")
    msg = (f"the image content contradicts the warp in {content['n_contradicted']} of {content['n_windows']} "
           f"checked windows ({where})")
    data = dict(n_contradicted=content["n_contradicted"], n_windows=content["n_windows"], share=content["share"],
                window=[int(v) for v in w0["window"]], offset_px=[float(v) for v in w0["offset_px"]],
                at_warp=float(w0["at_warp"]), best=float(w0["best"]))
    if content["n_contradicted"] >= 2 and content["share"] >= cfg.max_contradicted_share:
        f.refuse.append(Reason("content_contradicts_warp", msg + ": the GCPs there follow something other than the "
                               "ground (clouds, a repeated pattern, wrong matches), and the warp would misalign it",
                               maximum_share=float(cfg.max_contradicted_share), **data))
    else:
        f.warn.append(Reason("some_windows_contradict_warp", msg, **data))


def _decide(f: _Findings, cfg: QualityConfig) -> Verdict:
    """The status from the findings; ``--strict`` (``min_quality="aligned"``) refuses any warning."""
    status = "refused" if f.refuse else ("aligned-with-warnings" if f.warn else "aligned")
    if status == "aligned-with-warnings" and cfg.min_quality == "aligned":
        f.refuse.append(Reason("warnings_not_accepted", "warnings are not accepted (--strict): " + "; ".join(f.warn),
                               warnings=[getattr(w, "code", "other") for w in f.warn]))
        status = "refused"
    refused = status == "refused"
    return Verdict(status, f.refuse if refused else f.notes, f.warn, f.ev, already_aligned=f.already and not f.refuse,
                   applied=("none" if refused else ("identity" if f.already else "fitted")))


def assess(gcps: GCPSet, T, config: QualityConfig | None = None, *, valid: np.ndarray, factor: float = 1.0,
           modalities: Sequence[str] = ("optical", "optical"), n_raw: int | None = None,
           dedup: dict | None = None, similarity: Sequence[dict] | None = None,
           prior_warnings: Sequence[str] = (), inlier_ratio: float | None = None,
           tile_gcps: GCPSet | None = None, expected_rotation_deg: float = 0.0) -> Verdict:
    """The verdict for the final (independent) GCPs and the fitted ``T``.

    valid/factor: the valid overlap on a coarse grid (``factor`` work px per cell), for coverage and
    the correction lattice. n_raw: matches the matcher returned. inlier_ratio: the share of matches that
    survived the *outlier* filters (see :func:`outlier_survival`); when None, ``len(gcps) / n_raw`` is
    used, which is only right when nothing thinned or capped the GCPs. dedup: the
    :func:`independent_gcps` info. similarity: :func:`similarity_change` results (one per sampled
    tile, or None). prior_warnings: warnings the pipeline already raised (kept in the verdict).
    tile_gcps: the GCPs the per-tile agreement is measured on (default ``gcps``): the engine passes
    every filtered GCP when the fit used a spatially capped subset, so that a tile's median rests on
    all its points rather than on the few the cap kept (4 noisy SAR GCPs can miss by 1 px by chance).
    The verdict does not change ``T``: when ``already_aligned`` the caller applies the identity.

    The evidence steps run in this order, each adding its refusals and warnings
    (:mod:`ufm_coreg.geo.reasons` codes): GCP counts and inliers, held-out residuals, coverage,
    plausibility, tile agreement, significance and do no harm, image similarity, content check.
    """
    cfg = config or QualityConfig()
    n_raw = len(gcps) if n_raw is None else int(n_raw)
    floor = cfg.min_correction_px if cfg.min_correction_px is not None else systematic_floor(modalities)
    f = _Findings([], list(prior_warnings), {"thresholds": {**cfg.to_dict(), "min_correction_px": floor}})
    _count_step(f, gcps, cfg, n_raw, dedup, inlier_ratio)
    _held_out_step(f, gcps, T, cfg)
    _coverage_step(f, gcps, T, cfg, valid, factor)
    _plausibility_step(f, gcps, T, cfg, valid, factor, expected_rotation_deg)
    _tile_step(f, T, gcps if tile_gcps is None else tile_gcps, cfg)
    _significance_step(f, gcps, T, cfg, valid, factor, floor)
    _similarity_step(f, cfg, similarity)
    _content_step(f, cfg, similarity)
    return _decide(f, cfg)


def refused_verdict(reason: str, evidence: dict | None = None, warnings: Sequence[str] = ()) -> Verdict:
    """A ``refused`` verdict when no fit could be made (too few GCPs, no match)."""
    return Verdict("refused", [reason], list(warnings), evidence or {}, False, "none")


def _codes(messages) -> set:
    return {getattr(m, "code", "other") for m in messages}


def suggest(verdict: Verdict, context: dict) -> list[str]:
    """Next steps for a refused (or weak) run, from its evidence and ``context``, each a
    :class:`~ufm_coreg.geo.reasons.Reason` (codes in :data:`~ufm_coreg.geo.reasons.CODES`).

    context keys (all optional): ``tiles`` (the report's tile rows), ``max_shift`` (px),
    ``global_shifts`` (per tile (dx, dy) of the matcher's coarse search), ``coarse`` (the engine's
    coarse search, :func:`ufm_coreg.coarse.coarse_offset`), ``modality_sources``
    ({side: "given"|"guessed"}), ``modalities``, ``matcher``, ``masks`` (bool), ``work_res``,
    ``rotation`` (the rotation search's finding, None when it was not asked for).
    """
    out = []
    reasons = _codes(verdict.reasons)
    if "warnings_not_accepted" in reasons:
        out.append(Reason("accept_warnings", "review the warnings above; run without --strict (--min-quality "
                          "aligned-with-warnings) to accept them, or --force to write this result"))
    cov = (verdict.evidence or {}).get("coverage") or {}
    if cov.get("hull_fraction") is not None and cov["hull_fraction"] < 0.1:
        out.append(Reason("widen_coverage", "the GCPs cover a small part of the overlap: mask less (masks, "
                          "--min-valid), use more tiles (--max-tiles) or a simpler --transform (shift)",
                          hull_fraction=cov["hull_fraction"]))
    rows = [t for t in context.get("tiles", []) if not str(t.get("status", "")).startswith(("skipped", "not selected"))]
    if rows:
        no_match = [t for t in rows if not t.get("n_kept")]
        if len(no_match) > 0.5 * len(rows):
            out.append(Reason("try_another_band", f"matching failed in {len(no_match)} of {len(rows)} tiles (see the "
                              "tile map): try another band (--moving-band / --reference-band) that looks more like "
                              "the other image", n_failed=len(no_match), n_tiles=len(rows)))
    coarse = context.get("coarse") or {}
    if coarse.get("applied"):
        out.append(Reason("coarse_search_moved", f"the coarse search moved the moving tiles by {coarse.get('offset')} "
                          "px before matching; if the georeferencing is known to be closer than that, run with "
                          "--coarse-search off", offset=coarse.get("offset")))
    elif coarse.get("search_px") and not coarse.get("confident"):
        out.append(Reason("coarse_search_unsure", f"the coarse search (± {coarse['search_px']:g} px) found no "
                          "displacement it trusts; if the georeferencing may be off by more, give a larger "
                          "--max-shift", search_px=float(coarse["search_px"])))
    rotated = bool(reasons & {"implausible_rotation", "mirrored_model"})
    if "rotation" in context and context["rotation"] is None and (
            rotated or (coarse.get("search_px") and not coarse.get("confident"))):
        out.append(Reason("try_rotation_search", "if the moving raster may be rotated (by 90°, 180° or 270°), run "
                          "with --rotation-search"))
    ms = context.get("max_shift")
    gs = [np.hypot(*g) for g in context.get("global_shifts", []) if g is not None]
    if ms and gs and max(gs) > 0.7 * ms:
        out.append(Reason("raise_max_shift", f"the coarse search hit {max(gs):.1f} px of the {ms:g} px limit: give "
                          "a larger --max-shift", found_px=float(max(gs)), max_shift_px=float(ms)))
    elif not ms and gs and max(gs) > 10:
        out.append(Reason("give_max_shift", "large shifts were found: give --max-shift explicitly and check the "
                          "georeferencing", found_px=float(max(gs))))
    mods = tuple(context.get("modalities") or ())
    if any(v == "guessed" for v in (context.get("modality_sources") or {}).values()):
        out.append(Reason("set_modalities", f"the modalities were guessed ({' / '.join(mods)}): set "
                          "--moving-modality and --reference-modality", modalities=list(mods)))
    # windows aligned elsewhere than the warp: the GCPs followed something above or apart from the
    # ground (clouds, their shadows); a coarser grid merges the two further, a mask separates them
    content = bool({"content_contradicts_warp", "some_windows_contradict_warp"} & (reasons | _codes(verdict.warnings)))
    if len(mods) == 2 and mods[0] != mods[1] and not content:
        res = context.get("work_res")
        out.append(Reason("coarser_work_resolution", "cross-modal pairs match better at a coarser grid: try "
                          "--work-resolution " + (f"{2 * res:g}" if res else "twice the pixel size") + (
                              "; or --matcher structural" if context.get("matcher") == "classical" else ""),
                          work_resolution=(2 * res if res else None)))
    if not context.get("masks") and ("optical" in mods or "nir" in mods or "swir" in mods):
        ev = verdict.evidence or {}
        if content or ev.get("tiles", {}).get("max_px") or ev.get("coverage", {}).get("empty_quadrants"):
            out.append(Reason("mask_clouds", "clouds or water may hold wrong GCPs: mask them (--moving-qa FILE, "
                              "--cloud-screen, --moving-mask FILE)"))
    if not out:
        out.append(Reason("check_overlap", "check that the two rasters show the same area, and that they overlap"))
    return out


# --------------------------------------------------------------------------------------------------
# tile map
# --------------------------------------------------------------------------------------------------


def tile_map(grid, tile_rows: Sequence[dict], agreement: dict | None = None) -> dict:
    """A GeoJSON FeatureCollection (RFC 7946: WGS 84 lon/lat) with one polygon per tile.

    Properties: ``id``, ``status``, ``success`` (the tile gave kept GCPs), ``n_matches``, ``n_kept``,
    ``valid_fraction``, ``median_residual_px`` (from :func:`tile_agreement`, or None).
    """
    from pyproj import CRS, Transformer

    tr = Transformer.from_crs(CRS.from_wkt(grid.crs_wkt), CRS.from_epsg(4326), always_xy=True)
    per = (agreement or {}).get("per_tile", {})
    feats = []
    for t in tile_rows:
        w = t["window"]
        c0, r0, c1, r1 = w["col"], w["row"], w["col"] + w["width"], w["row"] + w["height"]
        edge = np.linspace(0.0, 1.0, 5)[:-1]
        ring = ([(c0 + (c1 - c0) * e, r0) for e in edge] + [(c1, r0 + (r1 - r0) * e) for e in edge]
                + [(c1 - (c1 - c0) * e, r1) for e in edge] + [(c0, r1 - (r1 - r0) * e) for e in edge])
        px = np.array(ring, float) - 0.5  # corners -> pixel-centre coordinates
        XY = grid.to_map(px)
        lon, lat = tr.transform(XY[:, 0], XY[:, 1])
        coords = [[round(float(a), 9), round(float(b), 9)] for a, b in zip(lon, lat)]
        coords.append(coords[0])
        res = per.get(str(t["id"]))
        feats.append({"type": "Feature", "id": int(t["id"]) + 1,
                      "geometry": {"type": "Polygon", "coordinates": [coords]},
                      "properties": {"id": int(t["id"]), "status": t.get("status"),
                                     "success": bool(t.get("n_kept", 0)), "n_matches": int(t.get("n_matches", 0)),
                                     "n_kept": int(t.get("n_kept", 0)),
                                     "valid_fraction": t.get("valid_fraction", t.get("valid_fraction_estimate")),
                                     "median_residual_px": None if res is None else float(np.hypot(*res))}})
    return {"type": "FeatureCollection", "name": "tiles", "features": feats,
            "ufm_note": "one polygon per tile of the work grid; success = the tile gave GCPs kept by the fit"}


def write_tile_map(path, grid, tile_rows: Sequence[dict], agreement: dict | None = None) -> None:
    """Write :func:`tile_map` as GeoJSON to ``path`` (the caller gives a temporary path)."""
    doc = tile_map(grid, tile_rows, agreement)
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, allow_nan=False, separators=(",", ":"))
        fh.write("\n")
