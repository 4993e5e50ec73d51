"""The matcher interface every matcher implements (UFM, the classical matcher, OpenCV baselines).

Pixel convention at this boundary: ``x`` = column, ``y`` = row, 0-based, the centre of the top-left
pixel is (0, 0). Keypoints are in the pixel coordinates of the arrays passed in.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["MatchResult", "BaseMatcher", "PerPairBatch", "drop_invalid", "lattice_starts", "same_grid_masks", "valid_mask",
           "available_cores"]


@dataclass
class MatchResult:
    """Putative correspondences between ``image0`` and ``image1``.

    keypoints0, keypoints1: (N, 2) float64, (x, y) in each image's pixels.
    confidence: (N,) in [0, 1], higher is better.
    sigma2: (N,) positional variance in image1 pixels² (fine-level uncertainty), or None when the
        matcher has no such estimate.
    extras: matcher-specific diagnostics (timings, counts) that are JSON-serialisable.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    confidence: np.ndarray
    sigma2: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keypoints0 = np.asarray(self.keypoints0, dtype=np.float64).reshape(-1, 2)
        self.keypoints1 = np.asarray(self.keypoints1, dtype=np.float64).reshape(-1, 2)
        self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(-1)
        if self.sigma2 is not None:
            self.sigma2 = np.asarray(self.sigma2, dtype=np.float64).reshape(-1)
        n = len(self.keypoints0)
        if len(self.keypoints1) != n or len(self.confidence) != n or (
            self.sigma2 is not None and len(self.sigma2) != n
        ):
            raise ValueError("MatchResult arrays must have the same length")

    def __len__(self) -> int:
        return len(self.keypoints0)

    @classmethod
    def empty(cls, **extras) -> "MatchResult":
        z = np.zeros((0, 2))
        return cls(z, z.copy(), np.zeros(0), None, dict(extras))

    def subset(self, keep: np.ndarray) -> "MatchResult":
        keep = np.asarray(keep)
        return MatchResult(
            self.keypoints0[keep],
            self.keypoints1[keep],
            self.confidence[keep],
            None if self.sigma2 is None else self.sigma2[keep],
            dict(self.extras),
        )


@runtime_checkable
class BaseMatcher(Protocol):
    """What the engine, the evaluation tools and the notebooks call.

    ``image0``/``image1``: numpy arrays H×W or H×W×C of any numeric dtype, any size (the two may differ).
    ``modalities``: names from :mod:`ufm_coreg.modalities` for image0 and image1.
    ``mask0``/``mask1``: optional boolean arrays, True where a pixel is valid; no keypoint may fall on
    an invalid pixel. NaN/inf pixels count as invalid.
    """

    name: str

    def match(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        modalities: Sequence[str] = ("optical", "optical"),
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
    ) -> MatchResult: ...

    def match_batch(
        self,
        pairs: Sequence[tuple[np.ndarray, np.ndarray]],
        modalities: Sequence[str] = ("optical", "optical"),
        masks: Sequence[tuple[np.ndarray | None, np.ndarray | None]] | None = None,
    ) -> list[MatchResult]: ...


def drop_invalid(result: MatchResult, mask0: np.ndarray | None, mask1: np.ndarray | None) -> MatchResult:
    """Remove matches whose keypoint (rounded to the nearest pixel) falls outside or on an invalid pixel."""
    keep = np.ones(len(result), bool)
    for kp, mask in ((result.keypoints0, mask0), (result.keypoints1, mask1)):
        if mask is None:
            continue
        h, w = mask.shape[:2]
        c = np.rint(kp[:, 0]).astype(int)
        r = np.rint(kp[:, 1]).astype(int)
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        ok = np.zeros(len(kp), bool)
        ok[inside] = mask[r[inside], c[inside]]
        keep &= ok
    return result.subset(keep)


def valid_mask(image: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """Boolean H×W "valid" mask of an H×W or H×W×C image: finite in every band and True in ``mask``."""
    img = np.asarray(image)
    ok = np.isfinite(img) if np.issubdtype(img.dtype, np.floating) else np.ones(img.shape, bool)
    if ok.ndim == 3:
        ok = ok.all(axis=2)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != ok.shape:
            raise ValueError(f"mask shape {mask.shape} does not match image shape {ok.shape}")
        ok &= mask
    return ok


def same_grid_masks(name: str, image0, image1, mask0=None, mask1=None) -> tuple[np.ndarray, np.ndarray]:
    """The valid masks of two tiles that must lie on one grid (same size), else a ValueError naming
    the matcher ``name``."""
    v0 = valid_mask(image0, mask0)
    v1 = valid_mask(image1, mask1)
    if v0.shape != v1.shape:
        raise ValueError(
            f"the {name} matcher needs tiles of the same size, got {v0.shape} and {v1.shape}; "
            "read both tiles onto the same work grid"
        )
    return v0, v1


class PerPairBatch:
    """``match_batch`` as one ``match`` per pair, for matchers with nothing to share between pairs."""

    def match_batch(
        self,
        pairs: Sequence[tuple[np.ndarray, np.ndarray]],
        modalities: Sequence[str] = ("optical", "optical"),
        masks: Sequence[tuple[np.ndarray | None, np.ndarray | None]] | None = None,
    ) -> list[MatchResult]:
        masks = masks if masks is not None else [(None, None)] * len(pairs)
        return [self.match(a, b, modalities, ma, mb) for (a, b), (ma, mb) in zip(pairs, masks)]


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS reports one)."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def lattice_starts(n: int, size: int, step: int) -> np.ndarray:
    """Start offsets of windows of ``size`` every ``step`` px along an axis of ``n`` px, the lattice
    centred: fixed by the tile alone (not by any estimate), so that repeated runs and overlapping tiles
    measure at the same places. Empty when ``size > n``."""
    k = (n - size) // step
    return ((n - size) - k * step) // 2 + step * np.arange(k + 1)
