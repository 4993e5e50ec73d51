"""Guided re-matching: a global model from a matcher's correspondences, then dense CFOG templates.

The network finds *where* two images correspond, but on this machine's training budget its matches
are only accurate to a few pixels and, under a few degrees of rotation or a few percent of scale,
sparse. The structural matcher (:mod:`ufm_coreg.matching.structural`) is precise and dense but
assumes that the two images differ by a shift: it votes one displacement per tile and searches
± 8 px around it, so a 5° rotation of a 900-px image (± 40 px at the corners) defeats it.

Guided re-matching combines the two (the "guided matching" step of classical pipelines):

1. a homography from the given correspondences (MAGSAC++, ``model_threshold`` px, at least
   ``min_matches`` inliers);
2. the moving image resampled onto the reference grid by it, so that what is left is a small,
   locally near-constant shift;
3. the structural matcher on the resampled pair (templates on a lattice of the reference, NCC of the
   oriented-gradient channels, sub-pixel vertex, its calibrated confidence and sigma²), its moving
   keypoints mapped back through the homography; no template vote or tile correlation first: the
   model has aligned the pair, so every template searches ± ``search_radius`` px around zero
   displacement (:class:`~ufm_coreg.matching.structural.StructuralMatcher` with ``max_shift=0``);
4. steps 1–3 once more from the new correspondences (``iterations``), unless their homography moves
   no corner of the reference by 0.5 px or more from the one just used (the pass would repeat), or
   (``settle_fraction``, the UFM pair preset's ``guided_settle``) the pass's templates already agree
   with one homography on that fraction of the lattice (a pass around that model would find them
   again; the fine pass refines it after); the
   reference's features are computed once for all passes (a model pass at twice the template step
   is no faster at pair level, because the dense passes stop early, and gives a worse model on the
   smooth Landsat thermal scene);
5. the guided set **replaces** the input only when more of it agrees with one homography at
   ``accept_threshold`` px than of the input (and at least ``min_matches``): a model that the
   templates do not confirm leaves the input as it was. On a lattice denser than ``accept_step``
   (24 px) the agreement is counted at that density (scaled by ``(step / 24)²``): overlapping
   templates see the same pixels, and on an unrelated scene the 16-px lattice's raw count passed the
   rule in 12 of 12 synthetic trials (four unrelated scenes × three coarse sets; 24 px: 2 of 12; the
   scaled 16-px count: 3 of 12). The rule is a first guard only: the engine's filters and trust
   checks judge every matcher's result as well.

After it, the UFM matcher verifies each pair (:func:`verify_matches`, the preset's ``verify_px=2.0``):
only the matches within 2 px of the pair's own MAGSAC++ homography at 3 px are returned, because the
2–3 px ones that a 3-px fit still counts tilt an eight-parameter model whose templates cover only an
image's centre (docs/MODEL.md, "Studied and not adopted"); the engine's tiles keep every match. Its last step on
a pair is the **fine pass** (:func:`fine_rematch`, the preset's ``fine_template=32``): the moving image
resampled by the pair's verified homography and matched again by 32-px templates every 8 px,
searched ± 4 px, twice unless the first pass moves the model by less than 0.5 px at every corner
(the preset's ``fine_settle_px``), joined to the pair's matches and verified: they reach to 16 px of the
borders instead of 32 and each sees less distortion (docs/MODEL.md, "Studied and not adopted"). The fine pass
refines a model, it cannot confirm one: on a pair whose model is wrong its templates still peak
somewhere within ± 4 px of it, so the count of matches it adds is no evidence (the structural
hypothesis is chosen before it runs; the engine's tiles do not run it).

Both searches are small and dense (every template around zero displacement, ± 8 or ± 4 px), so on
pairs they run from integral images of the two feature stacks' channel products, one displacement
for all templates at a time (``box_search``, the preset's field; the same surfaces as one FFT per
template, to float rounding); the engine's tiles keep the FFT search.

:func:`guided_from_model` runs steps 2–5 around a given model instead of a set's homography (the UFM
matcher's correlation hypothesis on small pairs: a whole-image shift); its set is kept when at least
``min_matches`` of it agree. Every fit of the passes, verification and the fine pass is a homography
unless ``model`` says ``"similarity"`` or ``"affine"`` (the UFM matcher's small pairs).

Input that needs no rescue is left alone: when 90 % of it (and at least 30 matches) already agrees
with one homography at 3 px, steps 2–5 are skipped (``skip_fraction``, ``skip_min``).

The templates search only a few pixels around the model, so the guided matches of a *wrong* model
would sit near that model; step 5 therefore compares agreement at a tight threshold (3 px), which
template peaks scattered over a ± 24 px search do not reach, and the engine's own checks (its
confidence threshold, the global-model and neighbour filters, the trust report) apply to the
result as to any matcher's.

The UFM matcher runs it with 64-px templates every 16 px (the preset's ``guided_template=64``,
``guided_step=16``); the structural matcher's own 96/32 measured level overall on 10 validation pairs
a category but lost the Sentinel-1 ↔ Sentinel-2 pairs (the model already removes what the larger
template's distinctiveness is for). On the validation split, pooled over five seeds of the
synthetic warps, a 16-px step gave Sentinel-1 ↔ Sentinel-2 AUC@5 31.1 against 23.4 at 24 px (the
crops are 120–256 px: 27 templates at 24 px, 65 at 16 px) and, over two seeds, the SRIF product
regime 26.5 against 25.4; 12 px and 48-px templates did no better. The engine's tiles
keep 24 px at most (``SCENE_STEP``: 361 templates a 512-px tile; at 16 px the Landsat thermal scene's
unwarped case was refused and its affine case fell back to the identity) and are thinned to what the
fit can use (:func:`scene_guided_step`: 64 templates a 512-px tile on a 64-tile scene). Measured on
the validation pairs and the scale benchmark: ``docs/MODEL.md`` ("The matcher around the network", "Studied and not adopted").
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass, fields

import numpy as np

from .base import MatchResult

__all__ = ["guided_rematch", "guided_from_model", "fine_rematch", "fit_homography", "verify_matches", "verify_mask", "scene_guided_step",
           "TEMPLATE", "STEP", "SCENE_STEP", "ACCEPT_STEP", "VERIFY_PX", "FINE_TEMPLATE", "FINE_STEP", "FINE_RADIUS",
           "FINE_ITERATIONS", "FINE_MAX_TEMPLATES"]

#: the guided templates' side and lattice step (px), the UFM matcher's defaults
TEMPLATE, STEP = 64, 16
#: the lattice step at which the acceptance rule (step 5) was set; denser lattices are counted at it
ACCEPT_STEP = 24
#: the engine's densest step (:func:`scene_guided_step`): a 512-px tile already holds 361 templates
#: at 24 px; 16 px measured no better on the Sentinel-1 scenes and worse on the Landsat thermal one
#: (docs/MODEL.md, "The matcher around the network")
SCENE_STEP = 24
#: the UFM matcher's last step on a pair (:func:`verify_matches`): matches farther than this from the
#: pair's own MAGSAC++ homography are dropped (docs/MODEL.md, "Studied and not adopted"); the engine's tiles keep
#: every match (its warps are not one homography a scene)
VERIFY_PX = 2.0
#: the fine pass (:func:`fine_rematch`): templates of this side every FINE_STEP px, searched ±
#: FINE_RADIUS px around the pair's verified homography, FINE_ITERATIONS times (docs/MODEL.md,
#: "Studied and not adopted")
FINE_TEMPLATE, FINE_STEP, FINE_RADIUS, FINE_ITERATIONS = 32, 8, 4, 2
#: the fine pass's most templates a pass: larger images get a coarser lattice (a 1,000-px image
#: keeps the 8-px step, 124² templates; a 4,000-px one gets 32 px, 125²)
FINE_MAX_TEMPLATES = 16384


def fit_homography(k0: np.ndarray, k1: np.ndarray, threshold: float,
                   model: str = "homography") -> tuple[np.ndarray | None, np.ndarray]:
    """MAGSAC++ homography k0 -> k1 (``threshold`` px in image 1; ``model``: or ``"affine"``,
    ``"similarity"``, as a 3×3 matrix); ``(H, inliers)``, H None when too few matches, the fit fails
    or H is singular (it is inverted to resample)."""
    from ..geo.homography import estimate_homography

    H, inl = estimate_homography(k0, k1, "magsac", threshold, model=model, confidence=0.999, max_iters=5000)
    if H is not None and abs(np.linalg.det(H)) < 1e-12:
        return None, np.zeros(len(inl), bool)
    return H, inl


def verify_mask(result: MatchResult, max_residual: float = VERIFY_PX, threshold: float = 3.0,
                min_keep: int = 8, model: str = "homography") -> np.ndarray | None:
    """The matches of ``result`` within ``max_residual`` px of its own MAGSAC++ homography at
    ``threshold`` px (``model``: or ``"affine"``, its own affine), as a boolean mask; None when there
    is nothing to verify against (no model, or fewer than ``min_keep`` matches in all or within the
    bound). See :func:`verify_matches`."""
    from ..geo.homography import apply_homography, estimate_homography

    if max_residual is None or len(result) < max(4, int(min_keep)):
        return None
    H, _ = estimate_homography(result.keypoints0, result.keypoints1, "magsac", float(threshold), model=model)
    if H is None:
        return None
    r = np.linalg.norm(apply_homography(H, result.keypoints0) - result.keypoints1, axis=1)
    keep = np.isfinite(r) & (r < float(max_residual))
    return keep if int(keep.sum()) >= int(min_keep) else None


def verify_matches(result: MatchResult, max_residual: float = VERIFY_PX, threshold: float = 3.0,
                   min_keep: int = 8, model: str = "homography") -> MatchResult:
    """Keep the matches of ``result`` within ``max_residual`` px of its own homography.

    The homography is MAGSAC++'s at ``threshold`` px (the evaluation's fit,
    :func:`~ufm_coreg.geo.homography.estimate_homography`); its inliers include matches 2–3 px off,
    which on a small image, or on templates that cover only its centre, tilt an eight-parameter
    homography by several pixels at the corners. Dropping them keeps the matches that the pair's one
    model explains to ``max_residual`` px. The result is returned unchanged when there is no model or
    fewer than ``min_keep`` matches would remain (nothing to verify against), or ``max_residual`` is
    None. ``extras`` records
    ``verified`` (whether the set was cut) and ``verify_dropped`` (how many were); the rule was chosen
    among others on the validation split (``experiments/study_verify_rules.py``, docs/MODEL.md
    "Studied and not adopted")."""
    keep = verify_mask(result, max_residual, threshold, min_keep, model)
    if keep is None:
        return result
    out = result.subset(keep)
    out.extras.update(verified=True, verify_dropped=int(len(result) - keep.sum()))
    return out


def guided_rematch(
    image0: np.ndarray,
    image1: np.ndarray,
    modalities,
    valid0: np.ndarray,
    valid1: np.ndarray,
    result: MatchResult,
    iterations: int = 2,
    model_threshold: float = 8.0,
    accept_threshold: float = 3.0,
    min_matches: int = 6,
    template_size: int = TEMPLATE,
    step: int = STEP,
    search_radius: int = 8,
    skip_fraction: float = 0.9,
    skip_min: int = 30,
    accept_step: int = ACCEPT_STEP,
    settle_fraction: float | None = None,
    box_search: bool = False,
    model: str = "homography",
) -> tuple[MatchResult, dict]:
    """Re-match ``image0`` (moving) to ``image1`` (reference) around the model of ``result``.

    ``image0``/``image1``: H×W or H×W×C arrays of ``modalities`` (m0, m1), any sizes;
    ``valid0``/``valid1``: boolean validity of each image (its own size); ``template_size``,
    ``step``, ``search_radius``: the structural matcher's templates on the resampled pair;
    ``iterations``: passes at most; ``skip_fraction``/``skip_min``: when at least that share of the input (and at least
    ``skip_min`` matches) already agrees with one homography at ``accept_threshold`` px, the input is
    returned as it is (nothing to rescue: on a large scene's roughly aligned tiles this is the common
    case). ``accept_step``: a lattice denser than this has its agreement count scaled by
    ``(step / accept_step)²`` before it is compared with the input's (see the module doc).
    ``settle_fraction``: no further pass once this fraction of the lattice (the reference's valid
    pixels over ``step``², as the UFM matcher's hypothesis gate counts it) agrees with one
    homography at ``accept_threshold`` px: the model is settled, a pass around the model it gives
    would find the same templates (None: every pass that moves the model). ``box_search``: the
    templates' search by :class:`~ufm_coreg.matching.structural.StructuralMatcher`'s integral-image
    surfaces (``match_features(box_search=True)``: the same to float rounding, faster on this
    lattice). ``model``: what every fit of the pass is (``"homography"``; ``"similarity"`` or
    ``"affine"``: the UFM matcher's small pairs, whose templates cover too little of the image for
    eight parameters). Returns
    ``(result', info)``: ``result'`` is the guided set or ``result`` itself (see the module doc);
    ``info`` says which and the agreement counts."""
    k0, k1 = result.keypoints0, result.keypoints1
    info: dict = {"guided": False}
    if len(k0) < min_matches:
        info["guided_reason"] = "too few matches for a model"
        return result, info
    _, inl_in = fit_homography(k0, k1, accept_threshold, model)
    base = int(inl_in.sum())
    if base >= max(skip_min, skip_fraction * len(k0)):
        info.update(guided_agree_input=base, guided_reason="the matches already agree with one model")
        return result, info
    H, inl = fit_homography(k0, k1, model_threshold, model)
    if H is None or int(inl.sum()) < min_matches:
        info["guided_reason"] = "no model with enough support"
        return result, info
    passes = _Passes(iterations, accept_threshold, min_matches, template_size, step, search_radius, accept_step,
                     settle_fraction, box_search, model)
    return _guided_passes(image0, image1, modalities, valid0, valid1, H, result, base, info, passes)


@dataclass(frozen=True)
class _Passes:
    """The settings of the guided passes (steps 2–5), as :func:`guided_rematch` documents them;
    :func:`guided_from_model` takes the same ones, with the same defaults."""

    iterations: int
    accept_threshold: float
    min_matches: int
    template_size: int
    step: int
    search_radius: int
    accept_step: int
    settle_fraction: float | None
    box_search: bool
    model: str


#: :func:`guided_rematch`'s defaults of the pass settings, the ones :func:`guided_from_model` uses
_PASS_DEFAULTS = {f.name: inspect.signature(guided_rematch).parameters[f.name].default for f in fields(_Passes)}


def guided_from_model(
    image0: np.ndarray,
    image1: np.ndarray,
    modalities,
    valid0: np.ndarray,
    valid1: np.ndarray,
    H: np.ndarray,
    extras: dict | None = None,
    **settings,
) -> tuple[MatchResult, dict]:
    """Guided re-matching (:func:`guided_rematch`, steps 2–5) around a given model instead of the
    homography of a set of matches: ``H`` maps ``image0`` (moving) pixels to ``image1`` (reference)
    pixels (the UFM matcher's correlation hypothesis: a whole-image shift,
    :func:`~ufm_coreg.matching.structural.masked_shift`). There is no input set to compare with: the
    guided set is returned when at least ``min_matches`` of it (counted as :func:`guided_rematch`
    counts) agree with one homography at ``accept_threshold`` px, otherwise an empty result.
    ``extras``: the result's extras (the guided pass adds its own). ``settings``: the pass settings
    of :func:`guided_rematch` by keyword (``iterations``, ``accept_threshold``, ``min_matches``,
    ``template_size``, ``step``, ``search_radius``, ``accept_step``, ``settle_fraction``,
    ``box_search``, ``model``), with its defaults and meanings; any other keyword is a TypeError.
    Returns ``(result, info)``."""
    unknown = [name for name in settings if name not in _PASS_DEFAULTS]
    if unknown:
        raise TypeError(f"guided_from_model() got an unexpected keyword argument {unknown[0]!r}")
    passes = _Passes(**{**_PASS_DEFAULTS, **settings})
    info: dict = {"guided": False}
    empty = MatchResult.empty(**dict(extras or {}))
    return _guided_passes(image0, image1, modalities, valid0, valid1, np.asarray(H, np.float64), empty, 0, info,
                          passes)


def _guided_passes(image0, image1, modalities, valid0, valid1, H, result: MatchResult, base: int, info: dict,
                   passes: _Passes) -> tuple[MatchResult, dict]:
    """Steps 2–5 of :func:`guided_rematch` from the model ``H`` with the settings ``passes``:
    ``result`` is returned when the templates do not confirm it (fewer than
    ``max(passes.min_matches, base + 1)`` agree, ``base``: the input's own agreement), else the best
    pass's set; ``info`` is updated and returned with it."""
    from ..modalities import normalize
    from .structural import StructuralMatcher

    p = passes
    # the resampled pair is aligned by the model up to a few px: no global shift to estimate, the
    # templates search ± search_radius px around zero displacement
    sm = StructuralMatcher(template_size=p.template_size, step=p.step, max_shift=0, search_radius=p.search_radius)
    lattice = max(1.0, float(np.count_nonzero(valid1)) / float(p.step) ** 2)
    corners = _corners(valid1.shape)
    m0, m1 = (tuple(modalities) + ("optical", "optical"))[:2]
    # each image normalised once by its own modality (SAR to dB, percentile stretch), so the
    # resampled pair goes to the structural matcher as two plain [0, 1] images; the reference's
    # features once for all passes
    img0 = normalize(image0, m0, valid0)
    f1 = sm.features(normalize(image1, m1, valid1), "optical", valid1)
    best: tuple[int, MatchResult] | None = None
    for _ in range(max(1, int(p.iterations))):
        g, g0 = _match_resampled(sm, img0, valid0, H, f1, valid1, p.box_search)
        if len(g) < p.min_matches:
            break
        H2, inl2 = fit_homography(g0, g.keypoints1, p.accept_threshold, p.model)
        if H2 is None:
            break
        n = int(inl2.sum())
        if best is None or n > best[0]:
            extras = dict(result.extras, guided=True, support_px=g.extras.get("support_px"), n_guided=int(len(g)))
            best = (n, MatchResult(g0, g.keypoints1, g.confidence, g.sigma2, extras))
        if p.settle_fraction is not None and n >= p.settle_fraction * lattice:
            info["guided_settled"] = True
            break  # the templates confirm the model widely: another pass would find them again
        if _corner_move(H2, H, corners) < 0.5:
            break  # the resampling model was already right: another pass would only repeat this one
        H = H2
    # overlapping templates see the same pixels: on a lattice denser than accept_step their agreement
    # is counted at accept_step's density, so that a denser lattice does not confirm a wrong model
    # by numbers alone
    density = min(1.0, (float(p.step) / float(p.accept_step)) ** 2)
    agree = None if best is None else best[0] * density
    info.update(guided_agree_input=base, guided_agree=None if best is None else best[0])
    if best is None or agree < max(p.min_matches, base + 1):
        info["guided_reason"] = "the templates did not confirm the model"
        return result, info
    info["guided"] = True
    return best[1], info


def _match_resampled(sm, img0: np.ndarray, valid0: np.ndarray, H: np.ndarray, f1: np.ndarray,
                     valid1: np.ndarray, box_search: bool = False) -> tuple[MatchResult, np.ndarray]:
    """The structural matcher ``sm`` on ``img0`` (normalised, [0, 1]) resampled onto the reference
    grid by ``H`` (``w0(q) = img0(H^-1 q)``) against the reference's features ``f1``: its result (in
    resampled pixels) and that result's moving keypoints mapped back to ``img0``'s pixels."""
    import cv2

    from ..geo.homography import apply_homography

    h1, w1 = valid1.shape[:2]
    w0 = cv2.warpPerspective(img0, H, (w1, h1), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    wv = cv2.warpPerspective(valid0.astype(np.float32), H, (w1, h1), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT) > 0.999
    g = sm.match_features(sm.features(w0, "optical", wv), f1, wv, valid1, box_search=box_search)
    return g, apply_homography(np.linalg.inv(H), g.keypoints0)


def fine_rematch(
    image0: np.ndarray,
    image1: np.ndarray,
    modalities,
    valid0: np.ndarray,
    valid1: np.ndarray,
    result: MatchResult,
    template_size: int = FINE_TEMPLATE,
    step: int = FINE_STEP,
    search_radius: int = FINE_RADIUS,
    iterations: int = FINE_ITERATIONS,
    verify_px: float | None = VERIFY_PX,
    threshold: float = 3.0,
    min_matches: int = 8,
    keep_input: bool = True,
    max_templates: int = FINE_MAX_TEMPLATES,
    settle_px: float | None = None,
    box_search: bool = False,
    model: str = "homography",
) -> tuple[MatchResult, dict]:
    """A pair's last pass: small, dense CFOG templates around its own (verified) homography.

    The guided pass (:func:`guided_rematch`) matches 64-px templates every 16 px, searched ± 8 px:
    distinctive enough to confirm or reject a model, but on a 128–256-px image their centres cover
    only the middle (32 px from every edge) and each 64-px template averages whatever residual
    distortion lies under it. Once a pair's model is settled — a MAGSAC++ homography at
    ``threshold`` px from at least ``min_matches`` inliers of ``result`` — the moving image is
    resampled by it and matched again with ``template_size``-px templates every ``step`` px,
    searched only ± ``search_radius`` px (what is left is sub-pixel to a few pixels); the new matches
    are mapped back, joined to ``result``'s (``keep_input``; False: they replace them) and verified
    (:func:`verify_matches`, ``verify_px``), and the pass repeats from that set's homography
    (``iterations``, each time joining the input with the new pass only), unless the pass's model
    moves no corner of the reference by ``settle_px`` or more from the one it resampled by (the next
    pass would resample by the same model; None: every pass); ``box_search`` as in
    :func:`guided_rematch`. On a large image the step
    grows (by 1 px) until a pass has at most ``max_templates`` templates. The set is returned
    unchanged when there is no model or a pass yields fewer than ``min_matches``. Returns
    ``(result', info)``; ``info["fine"]`` says whether it ran, ``fine_added`` how many matches the
    last pass added. Measured on the validation split: docs/MODEL.md, "Studied and not adopted"."""
    from ..modalities import normalize
    from .structural import StructuralMatcher

    info: dict = {"fine": False}
    if len(result) < min_matches:
        info["fine_reason"] = "too few matches for a model"
        return result, info
    H, inl = fit_homography(result.keypoints0, result.keypoints1, threshold, model)
    if H is None or int(inl.sum()) < min_matches:
        info["fine_reason"] = "no model with enough support"
        return result, info
    step = int(step)
    while _lattice_size(valid1.shape[:2], template_size, step) > max_templates:
        step += 1
    sm = StructuralMatcher(template_size=template_size, step=step, max_shift=0, search_radius=search_radius)
    m0, m1 = (tuple(modalities) + ("optical", "optical"))[:2]
    img0 = normalize(image0, m0, valid0)
    f1 = sm.features(normalize(image1, m1, valid1), "optical", valid1)
    out = result
    info["fine_step"] = step
    corners = _corners(valid1.shape)
    for it in range(max(1, int(iterations))):
        g, g0 = _match_resampled(sm, img0, valid0, H, f1, valid1, box_search)
        if len(g) < min_matches:
            break
        new = MatchResult(g0, g.keypoints1, g.confidence, g.sigma2, dict(result.extras))
        if keep_input:
            new = _join(result, new)
        new = verify_matches(new, verify_px, model=model)
        out = new
        info.update(fine=True, fine_added=int(len(g)), fine_passes=it + 1)
        used = H
        H, inl = fit_homography(out.keypoints0, out.keypoints1, threshold, model)
        if H is None or int(inl.sum()) < min_matches:
            break
        if settle_px is not None and _corner_move(used, H, corners) < float(settle_px):
            break  # the model the pass gives is the one it resampled by: another pass would repeat it
    out.extras.update(info)
    return out, info


def _corners(shape) -> np.ndarray:
    """The four corner pixels of an (h, w, ...) image, (x, y)."""
    h, w = shape[:2]
    return np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)


def _corner_move(Ha: np.ndarray, Hb: np.ndarray, corners: np.ndarray) -> float:
    """The farthest that the reference's ``corners`` map apart under two moving -> reference
    homographies' inverses (px of the moving image)."""
    from ..geo.homography import apply_homography

    a, b = apply_homography(np.linalg.inv(Ha), corners), apply_homography(np.linalg.inv(Hb), corners)
    return float(np.abs(a - b).max())


def _join(a: MatchResult, b: MatchResult) -> MatchResult:
    """The matches of ``a`` then ``b`` (extras: ``a``'s; sigma² only when both have it)."""
    sig = None if a.sigma2 is None or b.sigma2 is None else np.concatenate([a.sigma2, b.sigma2])
    return MatchResult(np.vstack([a.keypoints0, b.keypoints0]), np.vstack([a.keypoints1, b.keypoints1]),
                       np.concatenate([a.confidence, b.confidence]), sig, dict(a.extras))


def _lattice_size(shape, template: int, step: int) -> int:
    """Templates of side ``template`` every ``step`` px on an image of ``shape`` (h, w), as the
    structural matcher lays them out."""
    from .base import lattice_starts
    from .structural import template_side

    h, w = shape
    t = template_side(h, w, template)
    return len(lattice_starts(h, t, step)) * len(lattice_starts(w, t, step)) if h >= t and w >= t else 0


def scene_guided_step(n_tiles: int, tile_size: int, max_points: int, template: int = TEMPLATE, step: int = SCENE_STEP,
                      per_point: float = 4.0, floor: int = 64) -> int:
    """The guided template step for a scene of ``n_tiles`` tiles of ``tile_size`` px whose fit uses at
    most ``max_points`` GCPs: the smallest step from ``step`` up (by 8 px) whose lattice has at most
    ``per_point × max_points / n_tiles`` templates a tile, but no fewer than ``floor`` (the neighbour
    filters need neighbours). A one-tile scene keeps the 24-px lattice (``SCENE_STEP``; the pair-level
    default, 16 px, is for small images); 64 tiles of 512 px with the
    default 1,000 points get 64 templates a tile (step 64) instead of 361: the fit could not use more,
    and the guided pass costs about half (docs/MODEL.md, "The matcher around the network")."""
    want = max(float(floor), per_point * float(max_points) / max(1, int(n_tiles)))
    s = int(step)
    while _lattice_size((tile_size, tile_size), template, s) > want and s < tile_size:
        s += 8
    return s
