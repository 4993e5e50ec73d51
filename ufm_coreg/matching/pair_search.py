"""The engine's pair-level search: a scene of about one tile, a tile that found too little, or a tile
whose displacement disagrees with its neighbouring tiles' (:func:`ufm_coreg.engine.match.search_pairs`).

The engine's tile matcher runs the ``"scene"`` preset, the pair-level cascade switched off
(:data:`ufm_coreg.matching.presets.PRESETS`): a tile's matches go to the engine's own filters and
fit. On a scene no larger than one tile (a 120-px BigEarthNet patch, a 512-px chip) that leaves a
handful of matches: on a 120-px Sentinel-1 ↔ Sentinel-2 patch the network finds 5–11 verified
correspondences, too few for the engine's verdict. The information is there all the same:
oriented-gradient (CFOG) templates placed densely over the whole pair agree on one displacement. The
UFM pair preset finds it on such a small pair by its correlation hypothesis
(:class:`~ufm_coreg.matching.ufm.Matcher`, ``SMALL_SIDE``: 124–171 matches on the four BigEarthNet
patches whose content fixes a shift, none or the network's few on the other two); the dense pass
below is the same evidence for every matcher.

:func:`pair_search` matches one pair in three steps:

1. **the matcher's own pair-level search**: the matcher built with the caller's options (for UFM the
   ``"pair"`` preset unless the options name another: the hypotheses, guided re-matching,
   verification and the fine pass; the other matchers as they are);
2. **candidate models**: no displacement (the georeferencing as it is), the matcher's (a MAGSAC++
   homography of its matches when at least ``MIN_MODEL_MATCHES`` agree at 3 px, else their median
   displacement) and the structural matcher's template vote (± ``VOTE_SHIFT`` px, at most a quarter
   of the pair's smaller side);
3. **a dense structural pass around each candidate** (:class:`~ufm_coreg.matching.structural.StructuralMatcher`,
   ``DENSE_TEMPLATE``-px templates every ``DENSE_STEP`` px, searched ± ``DENSE_RADIUS`` px around
   the candidate, on the moving image resampled by it); the candidate whose dense matches
   (confidence ≥ ``MIN_CONFIDENCE``) most agree with one affine model at ``SUPPORT_PX`` wins (ties:
   the earlier, in the order above) and its dense matches are returned, provided at least
   ``MIN_SUPPORT_FRACTION`` of the pass's templates agree; otherwise the matcher's own result is.

The dense templates overlap (48-px templates 8 px apart), so their count is no independent evidence;
the engine thins them (``FilterConfig.thin_cell_px``), cross-validates its fit with buffers of the
template side (``support_px``) and judges the result like any other (refusals included). Measured on
the six BigEarthNet patches (``python benchmarks/bench_scenes.py --cases bigearthnet``): docs/benchmarks.md.
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from .base import MatchResult, drop_invalid

log = logging.getLogger(__name__)

__all__ = ["pair_search", "needs_pair_search", "research_tile", "DENSE_TEMPLATE", "DENSE_STEP", "DENSE_RADIUS",
           "MIN_TILE_MATCHES", "MAX_RESEARCHED_TILES"]

#: the dense pass's templates (px), their spacing (px) and search radius around a candidate (px)
DENSE_TEMPLATE = 48
DENSE_STEP = 8
DENSE_RADIUS = 6
#: the dense pass's spacing grows until a pass has at most this many templates (a 512-px tile: step 12)
MAX_TEMPLATES = 1600
#: dense matches below this confidence do not count for a candidate's support (the engine's own threshold)
MIN_CONFIDENCE = 0.2
#: a dense match supports a candidate when it lies within this of the candidates' affine (px)
SUPPORT_PX = 1.5
#: a candidate's dense set is used only when at least this share of the pass's templates support it
#: (the mirrored Sentinel-2 subset of the refusal suite: 31 of 223, 14 %; the BigEarthNet patches
#: that align: about 20-55 %)
MIN_SUPPORT_FRACTION = 0.18
#: the structural vote's search (px), at most a quarter of the pair's smaller side
VOTE_SHIFT = 32.0
#: a matcher's homography is a candidate when at least this many of its matches agree with it at 3 px
MIN_MODEL_MATCHES = 8
#: a tile whose matcher returned fewer matches than this is searched again at pair level
MIN_TILE_MATCHES = 16
#: at most this many tiles of a scene are searched again (the ones with the most valid pixels)
MAX_RESEARCHED_TILES = 4


def needs_pair_search(result, min_valid: float) -> bool:
    """Whether a tile's :class:`~ufm_coreg.execute.tasks.TileResult` calls for the pair-level search:
    it was matched or failed in the matcher (not skipped for too little valid data) and returned fewer
    than :data:`MIN_TILE_MATCHES` matches."""
    if result is None or result.status.startswith("skipped"):
        return False
    return result.valid_fraction >= min_valid and result.n_matches < MIN_TILE_MATCHES


def _support(k0: np.ndarray, k1: np.ndarray, conf: np.ndarray) -> int:
    """Dense matches of confidence ≥ MIN_CONFIDENCE within SUPPORT_PX of one MAGSAC++ affine."""
    import cv2

    ok = conf >= MIN_CONFIDENCE
    if ok.sum() < 4:
        return 0
    _, inl = cv2.estimateAffine2D(k1[ok].astype(np.float32), k0[ok].astype(np.float32), method=cv2.USAC_MAGSAC,
                                  ransacReprojThreshold=SUPPORT_PX, maxIters=2000, confidence=0.999)
    return 0 if inl is None else int(inl.sum())


def _translation(d) -> np.ndarray:
    """The homography that resamples the moving image by a displacement ``d`` (reference px -> moving
    px is ``p + d``; :func:`ufm_coreg.matching.guided._match_resampled` samples ``img0(H⁻¹ q)``)."""
    return np.array([[1.0, 0.0, -float(d[0])], [0.0, 1.0, -float(d[1])], [0.0, 0.0, 1.0]])


def _candidates(base: MatchResult, mov, mv, ref, rv, modalities) -> dict:
    """name -> homography H (moving -> reference, as :func:`~ufm_coreg.matching.guided._match_resampled` takes it)."""
    from .guided import fit_homography
    from .structural import StructuralMatcher

    out = {"none": np.eye(3)}
    if len(base) >= MIN_MODEL_MATCHES:
        H, inl = fit_homography(base.keypoints0, base.keypoints1, 3.0)
        if H is not None and int(inl.sum()) >= MIN_MODEL_MATCHES:
            out["matcher"] = H
    if "matcher" not in out and len(base) >= 3:
        out["matcher"] = _translation(np.median(base.keypoints0 - base.keypoints1, axis=0))
    h, w = rv.shape
    vote = StructuralMatcher(max_shift=min(VOTE_SHIFT, min(h, w) / 4.0)).match(mov, ref, modalities, mv, rv)
    if len(vote) >= 3:
        out["structural"] = _translation(np.median(vote.keypoints0 - vote.keypoints1, axis=0))
    return out


def pair_search(matcher, mov: np.ndarray, mv: np.ndarray, ref: np.ndarray, rv: np.ndarray,
                modalities: Sequence[str]) -> MatchResult:
    """Match moving ``mov`` to reference ``ref`` (one grid, validity ``mv``/``rv``) as one pair (module
    doc); ``matcher``: the matcher built with its pair-level options. ``extras["pair_search"]``: the
    candidates' support, the chosen one, the matcher's own count; ``support_px``: the template side."""
    from ..modalities import normalize
    from .guided import _match_resampled
    from .structural import StructuralMatcher, template_side

    t0 = time.perf_counter()
    m0, m1 = (tuple(modalities) + ("optical", "optical"))[:2]
    try:
        base = drop_invalid(matcher.match(mov, ref, modalities=(m0, m1), mask0=mv, mask1=rv), mv, rv)
    except Exception as exc:  # the dense pass can still find the pair
        log.warning("pair search: the matcher failed (%s); dense templates only", exc)
        base = MatchResult.empty(reason=str(exc))
    h, w = rv.shape
    t = template_side(h, w, DENSE_TEMPLATE)
    step = DENSE_STEP
    while ((max(h - t, 0) // step + 1) * (max(w - t, 0) // step + 1)) > MAX_TEMPLATES:
        step += 1
    sm = StructuralMatcher(template_size=t, step=step, max_shift=0, search_radius=DENSE_RADIUS)
    img0 = normalize(mov, m0, mv)
    f1 = sm.features(normalize(ref, m1, rv), "optical", rv)
    best = None
    support = {}
    for name, H in _candidates(base, mov, mv, ref, rv, (m0, m1)).items():
        try:
            g, g0 = _match_resampled(sm, img0, mv, H, f1, rv)
        except np.linalg.LinAlgError:  # a degenerate homography
            continue
        res = drop_invalid(MatchResult(g0, g.keypoints1, g.confidence, g.sigma2, {}), mv, rv)
        s = _support(res.keypoints0, res.keypoints1, res.confidence)
        support[name] = s
        n_templates = max(int(g.extras.get("n_patches") or len(g)), 1)
        if s >= MIN_SUPPORT_FRACTION * n_templates and (best is None or s > best[0]):
            best = (s, name, res)
    info = {"n_matcher": int(len(base)), "support": support, "template": t, "step": step,
            "radius": DENSE_RADIUS, "min_support_fraction": MIN_SUPPORT_FRACTION,
            "seconds": round(time.perf_counter() - t0, 3)}
    if best is None or best[0] == 0:
        info["chosen"] = "matcher"
        info["reason"] = "no candidate's dense templates agreed on one model"
        base.extras.update(pair_search=info)
        return base
    _, name, res = best
    info["chosen"] = name
    res.extras = {"matcher": "pair search", "support_px": t, "pair_search": info,
                  "base": {k: v for k, v in (base.extras or {}).items() if isinstance(v, (int, float, str, bool))}}
    return res


def research_tile(task, spec):
    """The pair-level search on one engine tile task (:class:`~ufm_coreg.execute.tasks.TileTask`), in
    this process: its window read as the task reads it, the matcher built from ``spec`` (the pair-level
    options), the result as a :class:`~ufm_coreg.execute.tasks.TileResult` (``extras["pair_search"]``)."""
    from ..execute.tasks import TileResult, _matcher, read_task

    t0 = time.perf_counter()
    mov, mv, ref, rv, frac = read_task(task)
    t1 = time.perf_counter()
    res = pair_search(_matcher(spec), mov, mv, ref, rv, task.modalities)
    extras = {k: v for k, v in (res.extras or {}).items() if isinstance(v, (int, float, str, bool, list, dict))}
    return TileResult(task.tile.id, "matched" if len(res) else "no matches", frac, res.keypoints0, res.keypoints1,
                      res.confidence, res.sigma2, t1 - t0, time.perf_counter() - t1, extras)
