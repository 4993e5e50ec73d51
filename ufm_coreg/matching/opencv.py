"""OpenCV feature-matching baselines: SIFT, ORB and AKAZE (names ``sift``, ``orb``, ``akaze``).

Each image is normalised to uint8 with :func:`ufm_coreg.modalities.normalize` for its modality, keypoints
are detected only on valid pixels (the OpenCV ``mask`` argument), descriptors are matched with a
brute-force matcher, then Lowe's ratio test and a mutual nearest-neighbour check keep the putative
matches. ``confidence = 1 - d1 / d2`` (distance to the best over the second-best candidate), in [0, 1].

Pixel convention: x = column, y = row, 0-based pixel centres (OpenCV's keypoint convention).
"""
from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from ..modalities import normalize
from .base import MatchResult, PerPairBatch, drop_invalid, valid_mask

__all__ = ["OpenCVMatcher", "SiftMatcher", "OrbMatcher", "AkazeMatcher", "to_uint8"]

log = logging.getLogger(__name__)


def to_uint8(image: np.ndarray, modality: str, valid: np.ndarray | None = None) -> np.ndarray:
    """Single-band uint8 version of ``image`` (H×W or H×W×C, any dtype) through the modality's
    robust normalisation; invalid pixels become 0."""
    return np.round(normalize(image, modality, valid) * 255.0).astype(np.uint8)


class OpenCVMatcher(PerPairBatch):
    """Shared detect / describe / match logic; subclasses provide :meth:`_create`.

    Parameters
    ----------
    max_keypoints: keep at most this many keypoints per image (strongest response first).
    ratio: Lowe's ratio-test threshold (d1 / d2 must be below it).
    mutual: keep only mutual nearest neighbours.
    erode: shrink the valid mask by this many pixels before detection so that descriptors do not
        straddle nodata borders.
    """

    name = "opencv"
    binary = False  # Hamming distance for binary descriptors

    def __init__(self, max_keypoints: int = 4000, ratio: float = 0.8, mutual: bool = True, erode: int = 2):
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        self.max_keypoints = int(max_keypoints)
        self.ratio = float(ratio)
        self.mutual = bool(mutual)
        self.erode = int(erode)
        self._detector = None

    # -- subclasses -----------------------------------------------------------------------------
    def _create(self):  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def detector(self):
        if self._detector is None:
            self._detector = self._create()
        return self._detector

    # -- matching -------------------------------------------------------------------------------
    def _detect(self, image, modality, mask):
        import cv2

        valid = valid_mask(image, mask)
        img8 = to_uint8(image, modality, valid)
        m8 = valid.astype(np.uint8) * 255
        if self.erode > 0 and not valid.all():
            k = 2 * self.erode + 1
            m8 = cv2.erode(m8, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=255)
        kps, desc = self.detector.detectAndCompute(img8, m8)
        if desc is None or len(kps) == 0:
            return np.zeros((0, 2)), None
        if len(kps) > self.max_keypoints:
            order = np.argsort([-k.response for k in kps], kind="stable")[: self.max_keypoints]
            kps = [kps[i] for i in order]
            desc = desc[order]
        pts = np.array([k.pt for k in kps], dtype=np.float64)
        return pts, desc

    def _match_descriptors(self, d0, d1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (idx0, idx1, confidence) after the ratio test and the mutual check."""
        import cv2

        norm = cv2.NORM_HAMMING if self.binary else cv2.NORM_L2
        if not self.binary:
            d0, d1 = d0.astype(np.float32), d1.astype(np.float32)
        bf = cv2.BFMatcher(norm, crossCheck=False)
        empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0))
        if len(d1) < 2 or len(d0) < 1:
            return empty
        knn = bf.knnMatch(d0, d1, k=2)
        i0, i1, conf = [], [], []
        for m in knn:
            if len(m) < 2:
                continue
            a, b = m
            if b.distance <= 0:
                continue
            r = a.distance / b.distance
            if r < self.ratio:
                i0.append(a.queryIdx)
                i1.append(a.trainIdx)
                conf.append(1.0 - r)
        if not i0:
            return empty
        i0, i1, conf = np.array(i0), np.array(i1), np.array(conf)
        if self.mutual:
            back = bf.match(d1, d0)  # best image0 descriptor for every image1 descriptor
            best0 = np.full(len(d1), -1)
            for m in back:
                best0[m.queryIdx] = m.trainIdx
            keep = best0[i1] == i0
            i0, i1, conf = i0[keep], i1[keep], conf[keep]
        return i0, i1, np.clip(conf, 0.0, 1.0)

    def match(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        modalities: Sequence[str] = ("optical", "optical"),
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
    ) -> MatchResult:
        """Match two images; see :class:`ufm_coreg.matching.base.BaseMatcher`. Keypoints are in the
        pixels of the arrays passed in; ``extras`` holds the keypoint counts."""
        m0, m1 = modalities
        p0, d0 = self._detect(image0, m0, mask0)
        p1, d1 = self._detect(image1, m1, mask1)
        extras = {"n_keypoints0": int(len(p0)), "n_keypoints1": int(len(p1))}
        if d0 is None or d1 is None:
            return MatchResult.empty(**extras)
        i0, i1, conf = self._match_descriptors(d0, d1)
        res = MatchResult(p0[i0], p1[i1], conf, None, extras)
        res = drop_invalid(res, valid_mask(image0, mask0), valid_mask(image1, mask1))
        order = np.argsort(-res.confidence, kind="stable")
        return res.subset(order)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(max_keypoints={self.max_keypoints}, ratio={self.ratio}, mutual={self.mutual})"


class SiftMatcher(OpenCVMatcher):
    """SIFT (cv2.SIFT_create) + L2 brute force, ratio 0.8, mutual check."""

    name = "sift"
    binary = False

    def _create(self):
        import cv2

        return cv2.SIFT_create(nfeatures=self.max_keypoints)


class OrbMatcher(OpenCVMatcher):
    """ORB (cv2.ORB_create, FAST threshold lowered for low-contrast imagery) + Hamming brute force."""

    name = "orb"
    binary = True

    def __init__(self, max_keypoints: int = 4000, ratio: float = 0.85, mutual: bool = True, erode: int = 2):
        super().__init__(max_keypoints, ratio, mutual, erode)

    def _create(self):
        import cv2

        return cv2.ORB_create(nfeatures=self.max_keypoints, fastThreshold=10, edgeThreshold=19, patchSize=19)


class AkazeMatcher(OpenCVMatcher):
    """AKAZE (cv2.AKAZE_create, MLDB binary descriptors, lowered threshold) + Hamming brute force."""

    name = "akaze"
    binary = True

    def _create(self):
        import cv2

        return cv2.AKAZE_create(threshold=1e-4)
