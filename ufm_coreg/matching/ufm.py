"""The public UFM matcher: numpy images in, :class:`~ufm_coreg.matching.base.MatchResult` out.

::

    from ufm_coreg import Matcher
    matcher = Matcher.from_pretrained()                  # "default", a registered name or a file
    matcher = Matcher(model)                             # from a UFM instance (training, tests)
    matcher = Matcher(model, preset="scene")             # the engine's scene-tile cascade
    result = matcher.match(image0, image1, modalities=("optical", "sar"), mask0=None, mask1=None)

The constructor takes the network's settings (device, input side, threshold, batch size, threads);
the pair-level cascade around the network is a named preset (:mod:`ufm_coreg.matching.presets`).

Pre-processing per image: validity = finite pixels (all bands) & the caller's mask; per-modality
normalisation to [0, 1] (:func:`ufm_coreg.modalities.normalize`); optional down-scaling so that the
longer side is at most ``max_side``; zero padding at the bottom/right to multiples of 8 (padding and
coarse cells that are less than half valid are masked). Keypoints are mapped back to input pixels
(x = column, y = row, 0-based pixel centres) and any keypoint on an invalid or outside pixel is
dropped. Inference runs under ``torch.inference_mode``, deterministically (no randomness); mixed
precision only on CUDA.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import ConfigError
from ..modalities import get_modality, modalities_with, normalize
from .base import MatchResult, available_cores, drop_invalid
from .presets import PRESETS, MatcherPreset, resolve_preset

__all__ = ["Matcher", "MatcherPreset", "PRESETS", "Prepared", "prepare_image", "to_input_pixels", "pick_device",
           "auto_batch_size", "cuda_free_bytes"]

#: pairs per network call with ``batch_size="auto"`` on a CPU
CPU_BATCH_SIZE = 4
#: with ``batch_size="auto"`` on CUDA a batch may use this fraction of the free GPU memory
GPU_MEMORY_FRACTION = 0.6
#: the largest automatic batch
MAX_AUTO_BATCH = 64
#: the network's default input side (``Matcher(max_side=...)``: larger images are downscaled for the
#: network and its template refinement; guided re-matching runs at full size). The network was trained on
#: 112-192 px crops; on the validation split 384 beat full size and 256 (SRIF product AUC@5 25.5 /
#: 25.1 / 24.7, published 8.4 / 7.1 / 7.3), and on 512-px engine tiles of speckled SAR its matches
#: are denser and closer (docs/MODEL.md, "Studied and not adopted")
DEFAULT_MAX_SIDE = 384
#: a pair is small when no image's smaller side exceeds this (px; the largest training crop side): it
#: gets the correlation hypothesis and similarity fits (:class:`Matcher`; 0: no pair
#: is). On the 120-px BigEarthNet patches of the scene-disjoint split (shifts up to 30 px, a quarter
#: of the image) the network's matches lie 19-30 px off at every input side (128-256) and the
#: structural matcher's 48-px templates every 32 px give 1-2 matches, too few to seed the guided
#: pass; every pair of the other scene-disjoint categories has an image of 226 px or more
SMALL_SIDE = 192
#: a small pair's fits (:data:`SMALL_SIDE`: verification, the fine pass, the correlation hypothesis's
#: guided pass) are similarities: on a 100-px image the templates cover too little for the eight
#: parameters of a homography, which bends to the matches near one edge. On six BigEarthNet patches
#: moved as the scene-disjoint split moves them (``experiments/study_small_pairs.py``: three seeds, 18
#: pairs, 12 of them of the four patches whose content fixes a shift) 11 pairs came within 10 px at
#: the corners with each model; within 5 px 4 with homographies, 8 with affines, 9 with similarities
#: (AUC@5 8.2 / 13.3 / 21.9)
SMALL_MODEL = "similarity"
#: the correlation hypothesis's guided lattice (:data:`SMALL_SIDE`): the fine pass's 32-px templates
#: every 8 px, their agreement counted at the density of a 16-px lattice (the pair preset's guided
#: step; :func:`~ufm_coreg.matching.guided.guided_rematch`, ``accept_step``). On the 18 pairs above:
#: 11 within 10 px (AUC@5 21.9); 64-px templates every 16 px 10 (20.1); 24-px ones 11 (24.2);
#: counted at 24 px (the guided pass's own rule) 3; counted at 12 px 12 (22.5), but the
#: correlation's set was also kept on three pairs of the two patches that fix no shift, 14-37 px off
CORRELATION_TEMPLATE, CORRELATION_STEP, CORRELATION_ACCEPT_STEP = 32, 8, 16
#: the correlation hypothesis gives no set when its peak stands out by less than this (1 - the best
#: NCC outside ± 3 px / the peak's). The four BigEarthNet patches that fix a shift, unmoved, stand
#: out by 0.36-0.49; 29SND 56_35, which fixes none, by 0.062 at a false peak 25 px away, and without
#: this floor its set went through the engine's pair-level search to an aligned answer 17.9 px off
#: (``benchmarks/bench_scenes.py --cases bigearthnet``, the affine case). Over the 18 moved pairs the
#: right shifts stood out by 0.02-0.44, the wrong ones by 0.07-0.12: the floor is a guard, not a test
CORRELATION_MIN_DISTINCTIVENESS = 0.08
log = logging.getLogger(__name__)
#: modalities on whose pairs the pair-level search tries its structural and scale hypotheses (scope "sar")
RADAR = modalities_with("radar")


@dataclass
class Prepared:
    """One image ready for the network: ``image`` [Hp, Wp] float32 in [0, 1] (padded), ``cells``
    [Hp/8, Wp/8] bool valid coarse cells, ``valid`` [H, W] bool validity in input pixels, ``scale``
    (sx, sy) = network pixels per input pixel along x and y, ``size`` (H, W) of the input,
    ``valid_net`` [h, w] bool validity at the network's scale (unpadded); ``origin`` (x0, y0): where
    the input starts in the caller's image (the preset's ``crop_to_valid`` cuts off invalid margins)."""

    image: np.ndarray
    cells: np.ndarray
    valid: np.ndarray
    scale: tuple[float, float]
    size: tuple[int, int]
    valid_net: np.ndarray
    origin: tuple[int, int] = (0, 0)


def to_input_pixels(kpts: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Network pixel coordinates (x, y) -> input pixel coordinates, for pixel-centre conventions.

    The network image is the input resized by ``scale`` = (sx, sy) (then padded at the bottom/right,
    which does not move coordinates): network pixel centre x' covers input ``(x' + 0.5) / sx - 0.5``.
    """
    kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
    sx, sy = scale
    out = np.empty_like(kpts)
    out[:, 0] = (kpts[:, 0] + 0.5) / sx - 0.5
    out[:, 1] = (kpts[:, 1] + 0.5) / sy - 0.5
    return out


def prepare_image(image: np.ndarray, modality: str, mask: np.ndarray | None = None,
                  max_side: int | None = None, multiple: int = 8, ref_side: int | None = None) -> Prepared:
    """Validity, normalisation, optional resize and padding (see :class:`Prepared`).

    ``max_side``: the image is shrunk so that ``ref_side`` (default: its own longer side) becomes at
    most ``max_side``; a pair's two images given the longer side of the larger one keep one scale."""
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ConfigError(f"expected an H×W or H×W×C image, got shape {img.shape}; pass a 2-D or 3-D array")
    h, w = img.shape[:2]
    valid = _validity(img, mask)
    if valid is None:
        raise ConfigError(f"mask shape {np.shape(mask)} does not match the image {img.shape[:2]}; pass an H×W mask")
    norm = normalize(img, modality, valid)
    vf = valid.astype(np.float32)
    sx = sy = 1.0
    side = max(h, w) if ref_side is None else max(int(ref_side), h, w)
    if max_side is not None and side > max_side:
        import cv2

        s = max_side / float(side)
        nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
        norm = cv2.resize(norm, (nw, nh), interpolation=cv2.INTER_AREA)
        vf = cv2.resize(vf, (nw, nh), interpolation=cv2.INTER_AREA)
        sx, sy = nw / w, nh / h
    hh, ww = norm.shape
    hp, wp = -(-hh // multiple) * multiple, -(-ww // multiple) * multiple
    pad = np.zeros((hp, wp), np.float32)
    pad[:hh, :ww] = norm
    vpad = np.zeros((hp, wp), np.float32)
    vpad[:hh, :ww] = vf
    cells = vpad.reshape(hp // 8, 8, wp // 8, 8).mean(axis=(1, 3)) >= 0.5
    return Prepared(pad, cells, valid, (sx, sy), (h, w), vf >= 0.5)


def pick_device(device: str = "auto") -> str:
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' asked for but torch sees no CUDA GPU; use --device cpu or auto")
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise ConfigError(f"unknown device {device!r}; use auto, cpu or cuda")
    return str(device)


def auto_batch_size(free_bytes: float, per_pair_bytes: float, fraction: float = GPU_MEMORY_FRACTION,
                    max_batch: int = MAX_AUTO_BATCH) -> int:
    """Pairs per network call that fit in ``fraction`` of ``free_bytes`` of GPU memory when one pair
    needs ``per_pair_bytes`` (its measured peak); at least 1, at most ``max_batch``."""
    if per_pair_bytes <= 0:
        return int(max_batch)
    return int(max(1, min(int(max_batch), (float(free_bytes) * fraction) // float(per_pair_bytes))))


def cuda_free_bytes(device) -> int:
    """Free memory of a CUDA device: the driver's free figure (``torch.cuda.mem_get_info``) plus what
    torch's caching allocator holds without using it."""
    import torch

    free, _total = torch.cuda.mem_get_info(device)
    cached = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    return int(free + max(0, cached))


def _is_oom(exc: BaseException) -> bool:
    import torch

    return isinstance(exc, torch.cuda.OutOfMemoryError) or (
        isinstance(exc, RuntimeError) and "out of memory" in str(exc).lower())


def _env_threads() -> int | None:
    """``OMP_NUM_THREADS`` when set (Dask's nanny sets it to 1 in its workers), else None."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        return None
    return n if n > 0 else None


def _support(res: MatchResult) -> int:
    """How many of a set's matches lie on one MAGSAC++ homography at 3 px (0 below 4 matches)."""
    from ..geo.homography import estimate_homography

    return int(estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)[1].sum()) if len(res) >= 4 else 0


def _validity(image: np.ndarray, mask) -> np.ndarray | None:
    """Finite in every band and inside ``mask`` (None when the mask's shape does not fit)."""
    valid = np.isfinite(image) if np.issubdtype(image.dtype, np.floating) else np.ones(image.shape, bool)
    if valid.ndim == 3:
        valid = valid.all(axis=2)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape[:2] != valid.shape:
            return None
        valid = valid & (m if m.ndim == 2 else m.all(axis=2))
    return valid


def _valid_crop(image, mask, margin: int = 0) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int]]:
    """``(image', mask', (x0, y0))``: the image and mask with every invalid margin wider than
    ``margin`` px cut off (invalid: not finite in every band, or outside ``mask``; a margin: the
    rows or columns outside the valid pixels' bounding box, on one side), and where the result starts
    in the image; unchanged when no margin is that wide or nothing is valid."""
    img = np.asarray(image)
    valid = _validity(img, mask)
    if valid is None:
        return img, mask, (0, 0)  # prepare_image says what is wrong
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if not len(rows):
        return img, mask, (0, 0)
    h, w = valid.shape
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    y0, y1 = (r0 if r0 > margin else 0), (r1 if h - r1 > margin else h)
    x0, x1 = (c0 if c0 > margin else 0), (c1 if w - c1 > margin else w)
    if (y0, y1, x0, x1) == (0, h, 0, w):
        return img, mask, (0, 0)
    return img[y0:y1, x0:x1], (None if mask is None else np.asarray(mask)[y0:y1, x0:x1]), (x0, y0)


class Matcher:
    """The learned UFM matcher (``name = "ufm"``); implements :class:`~ufm_coreg.matching.base.BaseMatcher`.

    model: a :class:`ufm_coreg.model.UFM` (:meth:`from_pretrained` loads registered or file weights);
    device: "auto" | "cpu" | "cuda"; max_side: down-scale images whose longer side exceeds it for the
    network (default :data:`DEFAULT_MAX_SIDE`, 384; None = never; the template refinement runs at the
    network's scale, guided re-matching on the full-size images); threshold: coarse confidence
    threshold (None = the model's); max_matches: most confident coarse matches refined per pair
    (bounds the fine-stage cost; None = all); max_shift: drop matches displaced by more than this
    many input pixels (both images on one grid, as the engine's tiles are); batch_size: pairs per
    network call in :meth:`match_batch`, or ``"auto"``: 4 on a CPU; on CUDA the first call of each
    image size runs one pair and measures its peak memory, later calls take as many pairs as fit in
    60 % of the free GPU memory (:func:`auto_batch_size`); a batch that runs out of GPU memory is
    halved and retried; amp: mixed precision on CUDA (the model computes its similarity and fine
    softmax in float32); threads: CPU threads (default: ``OMP_NUM_THREADS`` when set, as on Dask
    workers, else all cores available to this process); preset: the pair-level cascade, a name in
    :data:`~ufm_coreg.matching.presets.PRESETS` (``"pair"``, the default, or ``"scene"``) or a
    :class:`~ufm_coreg.matching.presets.MatcherPreset`.

    The cascade on each pair, in order (each step's settings are fields of the preset):

    1. **crop** (``crop_to_valid``): each image loses every invalid margin wider than ``crop_margin``
       px (the rows or columns on one side outside its valid pixels' bounding box) and the matches
       are moved back: such a margin moves the content farther than the network was trained on (a
       rotated image's black borders);
    2. **network** at ``max_side`` (with ``common_scale`` both images shrunk by one factor, the one
       that brings the larger image's longer side to that side), then **refinement** (``refine``):
       every match re-localised by CFOG template NCC, a ``refine_template`` px template searched
       ± ``refine_radius`` px (:func:`~ufm_coreg.matching.structural.refine_correspondences`); of
       the refined ones the best-correlated per cell of half the template side is kept (closer
       templates share most pixels: their errors are not independent);
    3. **guided re-matching** (``guided``, :func:`~ufm_coreg.matching.guided.guided_rematch`): the
       moving image resampled onto the reference by the homography of the network's matches and
       matched by ``guided_template`` px CFOG templates every ``guided_step`` px, at most twice (once
       when the first pass's templates agree with one homography on ``guided_settle`` of the
       lattice; ``box_search``: the templates searched from integral images); the guided set
       replaces the network's when more of it agrees with one homography at 3 px
       (``extras["guided"]`` says which). Without it none of the later steps but verification runs;
    4. **verification** (``verify_px``, :func:`~ufm_coreg.matching.guided.verify_matches`): matches
       farther than ``verify_px`` from the pair's own MAGSAC++ homography (3 px) are dropped;
    5. **recheck** (``recheck="same-modality"``): on a pair of one modality local phase correlation
       of the two images, the moving one warped back by the first set's homography, must measure at
       most 3 px in at least 8 windows of 128 px (:mod:`ufm_coreg.matching.content`); when it does not,
       the network runs again at each of ``recheck_sides`` (and the structural hypothesis with
       ``recheck_structural``), each a candidate of step 6 (``extras["recheck"]``). Cross-modal
       pairs are not rechecked: phase correlation compares intensities;
    6. **hypotheses**, unless the gate skips them (``hypothesis_gate``: the guided lattice around the
       first set's model agrees with one homography at 3 px on at least that fraction of its
       templates; ``extras["hypothesis_gate"]``): the network again with its longer side at most each
       of ``hypothesis_sides`` that changes its input (``scale_hypothesis``), and the structural
       matcher's result, its global shift searched ± ``hypothesis_max_shift`` px, on same-size pairs
       (``structural_hypothesis``), each guided and verified like the first set; of all candidates
       the one with the most matches on one homography at 3 px is kept, ties to the earlier
       (``extras["hypothesis"]``, e.g. ``"network@192"``). The scopes: ``"sar"``, a pair with a SAR
       side (the network is weakest on SAR at this training size), ``"always"`` or None;
    7. **fine pass** (``fine_template``, :func:`~ufm_coreg.matching.guided.fine_rematch`): the
       moving image resampled by the pair's verified homography and matched again with
       ``fine_template`` px templates every ``fine_step`` px, searched ± ``fine_radius`` px, twice
       (once when the first pass moves the model by less than ``fine_settle_px`` at every corner);
       the new matches join the pair's and are verified. Its search finds matches around any model,
       a wrong one too, so it says nothing for the model: ``extras["support"]`` keeps the set's
       matches on one homography before it (what the evaluation's rotation search ranks rotations
       by, :func:`ufm_coreg.eval.runner.match_pair`).

    A **small pair** (:data:`SMALL_SIDE`: no image's smaller side above it, a 120-px BigEarthNet patch)
    gets one more candidate in step 6 wherever the structural hypothesis runs or the pair is
    rechecked, whatever the gate says: the **correlation hypothesis** (``"correlation"``), the
    whole moving image's displacement against the whole reference by masked NCC of their CFOG
    features (± ``hypothesis_max_shift`` px), guided by :data:`CORRELATION_TEMPLATE` px templates
    every :data:`CORRELATION_STEP` px around it and verified; and its verification, fine pass and
    that candidate's guided fits are similarities (:data:`SMALL_MODEL`) instead of homographies.

    ``"scene"`` (the engine's tiles) runs steps 2-3 only and keeps every match.
    """

    name = "ufm"

    def __init__(self, model, device: str = "auto", max_side: int | None = DEFAULT_MAX_SIDE,
                 threshold: float | None = None, max_matches: int | None = 1000, max_shift: float | None = None,
                 batch_size: int | str = "auto", amp: bool = True, threads: int | None = None,
                 preset: str | MatcherPreset = "pair"):
        import torch

        self.preset = resolve_preset(preset)
        self.device = pick_device(device)
        self.model = model.to(self.device).eval()
        self.max_side = None if max_side is None else int(max_side)
        if self.max_side is not None and self.max_side < 16:
            raise ConfigError(f"max_side must be >= 16 px, got {max_side}")
        self.threshold = threshold
        self.max_matches = None if max_matches is None else int(max_matches)
        self.max_shift = max_shift
        self.auto_batch = batch_size == "auto" and self.device.startswith("cuda")
        self.batch_size = CPU_BATCH_SIZE if batch_size == "auto" else max(1, int(batch_size))
        self._pair_bytes: dict = {}  # image shapes -> measured peak GPU bytes per pair (auto batch)
        self._sizes: dict = {}  # image shapes -> pairs per call (auto batch, or halved after OOM)
        self.amp = bool(amp) and self.device.startswith("cuda")
        if self.device == "cpu":
            n = threads or _env_threads() or available_cores()
            if torch.get_num_threads() != n:
                torch.set_num_threads(n)

    @classmethod
    def from_pretrained(cls, name_or_path: str = "default", device: str = "auto", sha256: str | None = None,
                        **kw) -> "Matcher":
        """Load registered or file weights (the hash is checked; ``default`` without shipped weights
        raises :class:`~ufm_coreg.errors.WeightsError`); ``kw``: the constructor's other options."""
        from ..model.weights import load_weights

        dev = pick_device(device)
        return cls(load_weights(name_or_path, sha256=sha256, device=dev), device=dev, **kw)

    def __repr__(self) -> str:
        return (f"Matcher(ufm, device={self.device}, modalities={self.model.modalities}, max_side={self.max_side}, "
                f"threshold={self.threshold}, max_matches={self.max_matches}, max_shift={self.max_shift}, "
                f"preset={self.preset!r})")

    # ------------------------------------------------------------------ matching
    def match(self, image0, image1, modalities: Sequence[str] = ("optical", "optical"),
              mask0=None, mask1=None) -> MatchResult:
        return self.match_batch([(image0, image1)], modalities, [(mask0, mask1)])[0]

    def match_batch(self, pairs, modalities: Sequence[str] = ("optical", "optical"), masks=None) -> list[MatchResult]:
        """Match several pairs; pairs whose prepared sizes agree go through the network together.

        ``modalities`` is one (m0, m1) pair for all, or one pair per image pair."""
        pairs = list(pairs)
        if masks is None:
            masks = [(None, None)] * len(pairs)
        if len(masks) != len(pairs):
            raise ConfigError(f"got {len(masks)} mask pairs for {len(pairs)} image pairs; pass one per pair")
        if len(modalities) == 2 and all(isinstance(m, str) for m in modalities):
            mods = [tuple(modalities)] * len(pairs)
        else:
            mods = [tuple(m) for m in modalities]
            if len(mods) != len(pairs):
                raise ConfigError(f"got {len(mods)} modality pairs for {len(pairs)} image pairs")
        mods = [(get_modality(a).name, get_modality(b).name) for a, b in mods]
        offsets = [((0, 0), (0, 0))] * len(pairs)
        originals = list(zip(pairs, masks))  # the structural hypothesis's one grid (see _structural)
        if self.preset.crop_to_valid:
            cut = [(_valid_crop(i0, m0, self.preset.crop_margin), _valid_crop(i1, m1, self.preset.crop_margin))
                   for (i0, i1), (m0, m1) in zip(pairs, masks)]
            pairs = [(a[0], b[0]) for a, b in cut]
            masks = [(a[1], b[1]) for a, b in cut]
            offsets = [(a[2], b[2]) for a, b in cut]
        results = self._match_cropped(pairs, mods, masks, offsets, originals)
        for res, (o0, o1) in zip(results, offsets):
            if o0 != (0, 0) or o1 != (0, 0):
                res.keypoints0 = res.keypoints0 + np.asarray(o0, np.float64)
                res.keypoints1 = res.keypoints1 + np.asarray(o1, np.float64)
                res.extras["crop_offsets"] = [list(o0), list(o1)]
        return results

    def _prepare(self, pair, mods, masks, side, origins) -> tuple[Prepared, Prepared]:
        """Both images of a pair for the network with the longer side at most ``side``: with
        ``common_scale`` the longer side of the larger image sets one scale for both."""
        ref = max(max(np.shape(pair[0])[:2]), max(np.shape(pair[1])[:2])) if self.preset.common_scale else None
        out = tuple(prepare_image(pair[i], mods[i], masks[i], side, ref_side=ref) for i in (0, 1))
        for p, o in zip(out, origins):
            p.origin = tuple(o)
        return out

    def _match_cropped(self, pairs, mods, masks, offsets, originals) -> list[MatchResult]:
        """:meth:`match_batch` on pairs already cropped to their valid areas (``crop_to_valid``)."""
        prepared = [self._prepare(pairs[k], mods[k], masks[k], self.max_side, offsets[k]) for k in range(len(pairs))]
        results = self._network(prepared, mods)
        if self.preset.guided:
            for k, res in enumerate(results):
                if len(res):
                    results[k] = self._guide(pairs[k], mods[k], prepared[k], res)
        results = [self._verify(r, pairs[k]) for k, r in enumerate(results)]
        checks = [self._check(pairs[k], mods[k], prepared[k], r) for k, r in enumerate(results)]
        recheck = [c is not None and not c["confirmed"] for c in checks]
        gated = [self._gate(results[k], prepared[k], mods[k]) for k in range(len(pairs))]
        candidates = [{"network": r} for r in results]
        pre = self.preset
        for side in dict.fromkeys(pre.hypothesis_sides + pre.recheck_sides):  # in order, once each
            todo = [k for k in range(len(pairs))
                    if (recheck[k] and side in pre.recheck_sides)
                    or (side in pre.hypothesis_sides and self._runs(pre.scale_hypothesis, mods[k]) and not gated[k])]
            for k, r in self._scaled(pairs, mods, masks, prepared, side, todo).items():
                candidates[k]["network@%d" % side] = r
        for k in range(len(prepared)):
            g0, g1 = originals[k][0]
            wanted = ((recheck[k] and pre.recheck_structural)
                      or (self._runs(pre.structural_hypothesis, mods[k]) and not gated[k]))
            if self._candidate_runs(wanted, prepared[k]) and np.shape(g0)[:2] == np.shape(g1)[:2]:
                candidates[k]["structural"] = self._structural(pairs[k], mods[k], prepared[k], originals[k])
            if self._correlates(pairs[k], mods[k], prepared[k], recheck[k]):
                candidates[k]["correlation"] = self._correlation(pairs[k], mods[k], prepared[k])
        results = [self._choose(c) if len(c) > 1 else c["network"] for c in candidates]
        if self.preset.guided and self.preset.fine_template is not None:
            for res in results:  # the evidence for the model, before the fine pass densifies the set
                ex = res.extras
                ex["support"] = ex["hypothesis_support"][ex["hypothesis"]] if "hypothesis" in ex else _support(res)
            results = [self._fine(pairs[k], mods[k], prepared[k], res) for k, res in enumerate(results)]
        for res, check in zip(results, checks):
            if check is not None:
                res.extras["recheck"] = check
        return results

    def _network(self, prepared, mods) -> list[MatchResult]:
        """The network's matches of every prepared pair; pairs of one prepared size share calls."""
        results: list[MatchResult | None] = [None] * len(prepared)
        groups: dict = {}
        for k, (p0, p1) in enumerate(prepared):
            if not p0.cells.any() or not p1.cells.any():
                results[k] = MatchResult.empty(reason="no valid pixels", n_coarse=0)
                continue
            groups.setdefault((p0.image.shape, p1.image.shape), []).append(k)
        for key, idx in groups.items():
            s = 0
            while s < len(idx):
                chunk = idx[s : s + self._batch_for(key)]
                try:
                    outs = self._run([prepared[k] for k in chunk], [mods[k] for k in chunk], key)
                except Exception as exc:
                    if len(chunk) == 1 or not _is_oom(exc):
                        raise
                    self._sizes[key] = max(1, len(chunk) // 2)
                    log.warning("out of GPU memory with %d pairs per call; retrying with %d", len(chunk),
                                self._sizes[key])
                    self._empty_cache()
                    continue
                for k, res in zip(chunk, outs):
                    results[k] = res
                s += len(chunk)
        return results

    def _scaled(self, pairs, mods, masks, prepared, side: int, pending) -> dict:
        """One scale hypothesis (see ``scale_hypothesis`` and ``recheck``): pair index -> the
        network's matches with the longer side at most ``side``, guided and verified like the first
        pass's, for the pairs ``pending`` whose network input that changes."""
        todo, again = [], []
        for k in pending:
            (i0, i1), (m0, m1), (p0, p1) = pairs[k], masks[k], prepared[k]
            if not p0.cells.any() or not p1.cells.any():
                continue
            q = self._prepare(pairs[k], mods[k], masks[k], side, (p0.origin, p1.origin))
            if all(a.image.shape == b.image.shape for a, b in zip(q, prepared[k])):
                continue  # the same network input as the first pass
            todo.append(k)
            again.append(q)
        out = {}
        for k, q, res in zip(todo, again, self._network(again, [mods[k] for k in todo])):
            if len(res):
                res = self._guide(pairs[k], mods[k], q, res)
            out[k] = self._verify(res, pairs[k])
        return out

    def _small(self, images) -> bool:
        """Whether a pair is small: no image's smaller side above :data:`SMALL_SIDE`."""
        return max(min(np.shape(i)[:2]) for i in images) <= SMALL_SIDE

    def _model(self, images) -> str:
        """The model the pair-level steps fit on a pair: a homography, on a small pair
        :data:`SMALL_MODEL` (:data:`SMALL_SIDE`)."""
        return SMALL_MODEL if self._small(images) else "homography"

    def _verify(self, res: MatchResult, images) -> MatchResult:
        """Verification of one candidate set (see ``verify_px``): against its own homography, on a
        small pair (:data:`SMALL_SIDE`) against its own :data:`SMALL_MODEL`."""
        from .guided import verify_matches

        return verify_matches(res, self.preset.verify_px, model=self._model(images))  # verify_px None: unchanged

    def _check(self, images, mods, prepared, res: MatchResult) -> dict | None:
        """The recheck's test of a pair's first set (see ``recheck``): ``{"windows", "residual_px",
        "confirmed"}``, or None when the pair is not rechecked (cross-modal, off, not guided)."""
        if not self.preset.guided or self.preset.recheck is None or mods[0] != mods[1]:
            return None
        from ..geo.homography import estimate_homography
        from .content import confirmed, warp_residual

        (p0, p1), (i0, i1) = prepared, images
        H = estimate_homography(res.keypoints0, res.keypoints1, "magsac", 3.0)[0] if len(res) >= 4 else None
        grey = [255.0 * normalize(np.asarray(i), m, p.valid) for i, m, p in ((i0, mods[0], p0), (i1, mods[1], p1))]
        row = warp_residual(grey[0], grey[1], H, p0.valid, p1.valid)
        return dict(row, confirmed=confirmed(row))

    def _gate(self, res: MatchResult, prepared, mods) -> bool:
        """Whether the hypotheses are skipped on a pair because its first set is strongly supported
        (see ``hypothesis_gate``); the fraction goes to ``extras["hypothesis_gate"]``."""
        if self.preset.hypothesis_gate is None or not (self._runs(self.preset.scale_hypothesis, mods)
                                                or self._runs(self.preset.structural_hypothesis, mods)):
            return False
        # the evidence is the guided lattice's agreement with the first set's model (whether or not
        # it replaced the network's set): a network that is confidently wrong can put many matches on
        # one homography by itself, the templates around its model then find nothing
        agree = res.extras.get("guided_agree")
        lattice = max(1.0, float(prepared[1].valid.sum()) / float(self.preset.guided_step) ** 2)
        fraction = 0.0 if agree is None else float(agree) / lattice
        skip = fraction >= self.preset.hypothesis_gate
        res.extras["hypothesis_gate"] = {"support_fraction": round(fraction, 4), "skipped": bool(skip)}
        return skip

    def _runs(self, scope: str | None, mods) -> bool:
        """Whether a hypothesis of this scope (``"sar"``, ``"always"``, None) runs on a pair of ``mods``."""
        return self.preset.guided and scope is not None and (scope == "always" or any(m in RADAR for m in mods))

    def _structural(self, images, mods, prepared, original) -> MatchResult:
        """The structural matcher's result on the pair, re-matched guided and verified like the
        network's (see ``structural_hypothesis``). It runs on the pair as given (``original``: its
        two images on one grid and their masks, before ``crop_to_valid``), its matches moved into
        the cropped images (by the prepared images' ``origin``)."""
        from .structural import StructuralMatcher

        (g0, g1), (m0, m1) = original
        res = StructuralMatcher(max_shift=self.preset.hypothesis_max_shift).match(
            np.asarray(g0), np.asarray(g1), mods, _validity(np.asarray(g0), m0), _validity(np.asarray(g1), m1))
        (p0, p1) = prepared
        if len(res) and (p0.origin != (0, 0) or p1.origin != (0, 0)):
            res = MatchResult(res.keypoints0 - np.asarray(p0.origin, np.float64),
                              res.keypoints1 - np.asarray(p1.origin, np.float64), res.confidence, res.sigma2, res.extras)
            res = drop_invalid(res, p0.valid, p1.valid)
        if len(res):
            res = self._guide(images, mods, prepared, res)
        return self._verify(res, images)

    def _correlates(self, images, mods, prepared, recheck: bool) -> bool:
        """Whether the correlation hypothesis runs on a pair (see :data:`SMALL_SIDE`): a small pair with
        both images valid, rechecked or in the structural hypothesis's scope (the gate does not skip it)."""
        wanted = recheck or self._runs(self.preset.structural_hypothesis, mods)
        return self._candidate_runs(wanted, prepared) and self._small(images)

    @staticmethod
    def _candidate_runs(wanted: bool, prepared) -> bool:
        """Whether a hypothesis's candidate set is computed on a pair: ``wanted`` (its scope, the
        recheck or the gate asks for it) and both prepared images have valid cells."""
        p0, p1 = prepared
        return bool(wanted) and bool(p0.cells.any()) and bool(p1.cells.any())

    def _correlation(self, images, mods, prepared) -> MatchResult:
        """The correlation hypothesis's set (see :data:`SMALL_SIDE`): the displacement of the whole
        moving image against the whole reference by masked NCC of their CFOG features
        (:func:`~ufm_coreg.matching.structural.masked_shift`, ± ``hypothesis_max_shift`` px), the
        guided pass around that shift (:func:`~ufm_coreg.matching.guided.guided_from_model`, the
        lattice of :data:`CORRELATION_TEMPLATE`) and verification, like the other candidates;
        ``extras["correlation"]``: the shift, its NCC and distinctiveness."""
        from .guided import guided_from_model
        from .structural import StructuralMatcher, masked_shift

        (p0, p1), (i0, i1), pre = prepared, images, self.preset
        sm = StructuralMatcher()
        d, ncc, distinct = masked_shift(sm.features(np.asarray(i0), mods[0], p0.valid),
                                        sm.features(np.asarray(i1), mods[1], p1.valid), pre.hypothesis_max_shift)
        info = {"shift": [round(float(v), 3) for v in d], "ncc": round(ncc, 4), "distinctiveness": round(distinct, 4)}
        if not np.isfinite(d).all():
            return MatchResult.empty(reason="no displacement overlaps enough", correlation=info)
        if distinct < CORRELATION_MIN_DISTINCTIVENESS:
            return MatchResult.empty(reason="no displacement stands out", correlation=info)
        H = np.array([[1.0, 0.0, -d[0]], [0.0, 1.0, -d[1]], [0.0, 0.0, 1.0]])  # moving px -> reference px
        out, ginfo = guided_from_model(i0, i1, mods, p0.valid, p1.valid, H, {"correlation": info},
                                       template_size=CORRELATION_TEMPLATE, step=CORRELATION_STEP,
                                       accept_step=CORRELATION_ACCEPT_STEP, settle_fraction=pre.guided_settle,
                                       box_search=pre.box_search, model=self._model(images))
        if ginfo["guided"]:
            out = self._keep_valid(out, p0, p1)
        out.extras.update(ginfo)
        return self._verify(out, images)

    @staticmethod
    def _choose(candidates: dict) -> MatchResult:
        """Of named candidate sets (the first is the network's), the one with the most matches on one
        MAGSAC++ homography at 3 px; ties keep the earlier."""
        counts = {name: _support(r) for name, r in candidates.items()}
        best = max(counts, key=lambda name: counts[name])  # the first of equal counts
        out = candidates[best]
        out.extras.update(hypothesis=best, hypothesis_support=counts)
        return out

    def _guide(self, images, mods, prepared, res: MatchResult) -> MatchResult:
        """Guided re-matching of one pair's result (see ``guided``), in input pixels."""
        from .guided import guided_rematch

        (p0, p1), (i0, i1) = prepared, images
        pre = self.preset
        out, info = guided_rematch(i0, i1, mods, p0.valid, p1.valid, res, template_size=pre.guided_template,
                                   step=pre.guided_step, settle_fraction=pre.guided_settle,
                                   box_search=pre.box_search)
        if info["guided"]:
            out = self._keep_valid(out, p0, p1)
        out.extras.update(info)
        return out

    def _fine(self, images, mods, prepared, res: MatchResult) -> MatchResult:
        """The fine pass on one pair's final set (see ``fine_template``), in input pixels."""
        from .guided import fine_rematch

        (p0, p1), (i0, i1) = prepared, images
        pre = self.preset
        out, info = fine_rematch(i0, i1, mods, p0.valid, p1.valid, res, template_size=pre.fine_template,
                                 step=pre.fine_step, search_radius=pre.fine_radius, verify_px=pre.verify_px,
                                 settle_px=pre.fine_settle_px, box_search=pre.box_search,
                                 model=self._model(images))
        return self._keep_valid(out, p0, p1) if info["fine"] else out

    def _keep_valid(self, res: MatchResult, p0: Prepared, p1: Prepared) -> MatchResult:
        """Drop matches displaced by more than ``max_shift`` and those on invalid pixels."""
        if self.max_shift is not None:  # the displacement in the caller's images (see ``origin``)
            d = (res.keypoints1 + np.asarray(p1.origin, np.float64)) - (res.keypoints0 + np.asarray(p0.origin, np.float64))
            res = res.subset(np.linalg.norm(d, axis=1) <= self.max_shift)
        return drop_invalid(res, p0.valid, p1.valid)

    def _batch_for(self, key) -> int:
        """Pairs per network call for images of shapes ``key``."""
        if key in self._sizes:
            return self._sizes[key]
        if not self.auto_batch:
            return self.batch_size
        if key not in self._pair_bytes:
            return 1  # the probe: one pair, its peak memory is measured
        n = auto_batch_size(cuda_free_bytes(self.device), self._pair_bytes[key])
        log.info("automatic batch size for %s images: %d pairs per call (%.0f MB per pair measured)", key, n,
                 self._pair_bytes[key] / 2**20)
        self._sizes[key] = n
        return n

    def _empty_cache(self) -> None:
        import torch

        if self.device.startswith("cuda"):
            torch.cuda.empty_cache()

    def _run(self, items, mods, key=None) -> list[MatchResult]:
        import torch

        dev = self.device
        probe = self.auto_batch and key is not None and key not in self._pair_bytes
        if probe:
            torch.cuda.reset_peak_memory_stats(dev)
            base = torch.cuda.memory_allocated(dev)
        with torch.inference_mode():
            img0 = torch.from_numpy(np.stack([p0.image for p0, _ in items]))[:, None].to(dev)
            img1 = torch.from_numpy(np.stack([p1.image for _, p1 in items]))[:, None].to(dev)
            m0 = torch.from_numpy(np.stack([p0.cells for p0, _ in items])).to(dev)
            m1 = torch.from_numpy(np.stack([p1.cells for _, p1 in items])).to(dev)
            if self.amp:
                dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
                with torch.autocast("cuda", dtype=dtype):
                    out = self.model.match(img0, img1, mods, m0, m1, threshold=self.threshold,
                                           max_matches=self.max_matches)
            else:
                out = self.model.match(img0, img1, mods, m0, m1, threshold=self.threshold,
                                           max_matches=self.max_matches)
            out = {k: v.float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy() for k, v in out.items()}
        if probe:
            self._pair_bytes[key] = max(1, torch.cuda.max_memory_allocated(dev) - base) / len(items)
        results = []
        for b, (p0, p1) in enumerate(items):
            sel = out["b_ids"] == b
            n0, n1 = out["kpts0"][sel], out["kpts1"][sel]
            conf, s2 = np.clip(out["conf"][sel], 0.0, 1.0), out["sigma2"][sel]
            extras = {"n_coarse": int(sel.sum()), "scale0": list(p0.scale), "scale1": list(p1.scale)}
            if self.preset.refine is not None:
                n0, n1, conf, s2 = self._refine(p0, p1, n0, n1, conf)
                extras.update(refine=self.preset.refine, n_refined=int(len(n0)), support_px=self.preset.refine_template)
            k0 = to_input_pixels(n0, p0.scale)
            k1 = to_input_pixels(n1, p1.scale)
            s2 = s2 / (p1.scale[0] * p1.scale[1])
            res = MatchResult(k0, k1, conf, s2, extras)
            results.append(self._keep_valid(res, p0, p1))
        return results

    def _refine(self, p0: Prepared, p1: Prepared, n0, n1, conf):
        """CFOG template refinement of one pair's matches, in network pixels (see ``refine``)."""
        from ..geo.filtering import best_per_cell
        from .structural import cfog_features, refine_correspondences

        feats = []
        for p in (p0, p1):
            h, w = p.valid_net.shape
            feats.append(cfog_features(p.image[:h, :w], p.valid_net))
        idx, r0, r1, ncc, sig2 = refine_correspondences(
            feats[0], feats[1], n0, n1, self.preset.refine_template, self.preset.refine_radius
        )
        # the network's correspondence moved to the template centre in the reference (integer pixel);
        # templates closer than half their side share most pixels, so their errors are correlated:
        # one match (the best-correlated) per cell of half the template side
        keep = best_per_cell(r1, ncc, max(1, self.preset.refine_template // 2))
        return r0[keep], r1[keep], conf[idx][keep], sig2[keep]

