"""Periodic validation during training on the held-out split, through the matcher's inference path.

Pairs come from :mod:`ufm_coreg.eval.pairs` (never trained on: SRIF 141-160 re-warped to the product
regime, and the same-grid validation regions warped by known synthetic homographies with a fixed
seed). Each pair is centre-cropped to at most ``max_size`` (the crop keeps ``H_gt`` exact) and matched
by the public :class:`ufm_coreg.matching.ufm.Matcher` wrapped around the model being trained (its
per-modality normalisation, padding, masks and keypoint mapping, as in production). Metrics
(:mod:`ufm_coreg.eval.metrics`): MMA at 1/3/5 px (mean over pairs, percent), homography AUC at
3/5/10 px of the mean corner error (percent; a failed fit counts as an infinite error), matches per pair.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["ValPair", "Validator", "load_val_pairs"]


@dataclass
class ValPair:
    set_name: str
    category: str
    id: str
    image0: np.ndarray  #: the raw image (any dtype), cropped
    image1: np.ndarray
    mask0: np.ndarray | None  #: bool [h, w] valid pixels
    mask1: np.ndarray | None
    H_gt: np.ndarray
    modalities: tuple[str, str]


def _centre_crop(pair, max_size: int):
    from ..eval.pairs import crop_pair

    h0, w0 = pair.image0.shape[:2]
    h1, w1 = pair.image1.shape[:2]
    h, w = min(h0, h1, max_size), min(w0, w1, max_size)
    y0, x0 = (h0 - h) // 2, (w0 - w) // 2
    if (h0, w0) == (h1, w1):
        return crop_pair(pair, (x0, y0, x0 + w, y0 + h))
    # different sizes: crop each around its own centre and fix H_gt
    from ..eval.pairs import translation

    y1, x1 = (h1 - h) // 2, (w1 - w) // 2
    H = np.linalg.inv(translation(x1, y1)) @ pair.H_gt @ translation(x0, y0)
    pair.image0, pair.image1 = pair.image0[y0:y0 + h, x0:x0 + w], pair.image1[y1:y1 + h, x1:x1 + w]
    pair.mask0 = None if pair.mask0 is None else pair.mask0[y0:y0 + h, x0:x0 + w]
    pair.mask1 = None if pair.mask1 is None else pair.mask1[y1:y1 + h, x1:x1 + w]
    pair.H_gt = H / H[2, 2]
    return pair


def load_val_pairs(vcfg, root=None) -> list[ValPair]:
    """The validation pairs of a ``ValidationSection``, loaded and cropped."""
    from ..eval.pairs import make_pair_set

    out: list[ValPair] = []
    cats = list(vcfg.categories) if vcfg.categories else None
    for name in vcfg.sets:
        for spec in make_pair_set(name, root, vcfg.limit, vcfg.seed, cats):
            p = _centre_crop(spec.load(), vcfg.max_size)
            h, w = p.image0.shape[:2]
            if h < 32 or w < 32:
                continue
            m0 = None if p.mask0 is None else np.asarray(p.mask0, bool)
            m1 = None if p.mask1 is None else np.asarray(p.mask1, bool)
            out.append(ValPair(p.set_name, p.category, p.id, p.image0, p.image1, m0, m1,
                               np.asarray(p.H_gt, np.float64), tuple(p.modalities)))
    return out


class Validator:
    """Runs the validation pairs through the public Matcher (around ``model``) and aggregates the metrics."""

    def __init__(self, pairs: list[ValPair], mma_thresholds=(1, 3, 5), auc_thresholds=(3, 5, 10),
                 threshold: float | None = None):
        self.pairs = pairs
        self.threshold = threshold
        self.mma_thresholds = tuple(mma_thresholds)
        self.auc_thresholds = tuple(auc_thresholds)

    @classmethod
    def from_config(cls, vcfg, root=None) -> "Validator":
        return cls(load_val_pairs(vcfg, root), vcfg.mma_thresholds, vcfg.auc_thresholds, vcfg.threshold)

    def run(self, model, device="cpu") -> dict:
        """Metrics: ``mma@t`` and ``auc@t`` (percent) overall and per set (``<set>/mma@1`` ...),
        ``matches`` (mean per pair), ``n_pairs``, ``seconds``."""
        import torch

        from ..eval.metrics import corner_error, homography_auc, mma
        from ..geo.homography import estimate_homography

        t0 = time.time()
        was_training = model.training
        import dataclasses

        from ..matching.ufm import PRESETS, Matcher

        # the network's own positions at full size (no template refinement, no guided re-matching, no
        # downscaling), so that every training log measures the same thing
        preset = dataclasses.replace(PRESETS["pair"], refine=None, guided=False)
        matcher = Matcher(model, device=device, threshold=self.threshold, threads=torch.get_num_threads(),
                          max_side=None, preset=preset)
        rows = []
        for p in self.pairs:
            res = matcher.match(p.image0, p.image1, p.modalities, p.mask0, p.mask1)
            k0 = np.asarray(res.keypoints0, np.float64)
            k1 = np.asarray(res.keypoints1, np.float64)
            m = np.asarray(mma(k0, k1, p.H_gt, self.mma_thresholds), dtype=np.float64) if len(k0) else \
                np.zeros(len(self.mma_thresholds))
            H, _ = estimate_homography(k0, k1) if len(k0) >= 4 else (None, None)
            err = corner_error(H, p.H_gt, p.image0.shape[:2]) if H is not None else float("inf")
            rows.append((p.set_name, m, err, len(k0)))
        if was_training:
            model.train()
        res: dict = {"n_pairs": len(rows), "seconds": round(time.time() - t0, 2)}

        def agg(sel, prefix):
            if not sel:
                return
            mm = np.mean([r[1] for r in sel], axis=0)  # eval.metrics.mma gives fractions
            for t, v in zip(self.mma_thresholds, mm):
                res[f"{prefix}mma@{t:g}"] = round(float(v) * 100.0, 2)
            aucs = homography_auc([r[2] for r in sel], self.auc_thresholds)
            for t, v in zip(self.auc_thresholds, aucs):
                res[f"{prefix}auc@{t:g}"] = round(float(v), 2)
            res[f"{prefix}matches"] = round(float(np.mean([r[3] for r in sel])), 1)

        agg(rows, "")
        for s in sorted({r[0] for r in rows}):
            agg([r for r in rows if r[0] == s], f"{s}/")
        return res
