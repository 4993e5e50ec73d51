"""Ground control points on the work grid: the set every filter, fit and export passes around.

Conventions (see DESIGN.md): coordinates are work-grid pixels, ``x`` = column, ``y`` = row, 0-based,
the centre of the top-left pixel is (0, 0). ``ref_xy`` is where a feature truly lies (reference
image), ``mov_xy`` where the same feature appears in the moving image as it is georeferenced now. A
fitted transform ``T`` satisfies ``T(ref_xy) ≈ mov_xy``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["GCPSet", "DEFAULT_SIGMA2", "SIGMA2_FLOOR"]

#: positional variance (px²) used when a matcher gives none
DEFAULT_SIGMA2 = 0.25
#: smallest variance used for weighting (px²)
SIGMA2_FLOOR = 0.0025


@dataclass
class GCPSet:
    """N ground control points on the work grid.

    ref_xy: (N, 2) float64 reference work-grid pixels (where the feature truly is).
    mov_xy: (N, 2) float64 moving work-grid pixels (where it appears in the moving image now).
    confidence: (N,) float64 in [0, 1].
    sigma2: (N,) float64 positional variance in px² (``DEFAULT_SIGMA2`` when unknown).
    tile_id: (N,) int64 index of the tile that produced the point (-1 when unknown).
    """

    ref_xy: np.ndarray
    mov_xy: np.ndarray
    confidence: np.ndarray | None = None
    sigma2: np.ndarray | None = None
    tile_id: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.ref_xy = np.asarray(self.ref_xy, dtype=np.float64).reshape(-1, 2)
        self.mov_xy = np.asarray(self.mov_xy, dtype=np.float64).reshape(-1, 2)
        n = len(self.ref_xy)
        if self.confidence is None:
            self.confidence = np.ones(n)
        if self.sigma2 is None:
            self.sigma2 = np.full(n, DEFAULT_SIGMA2)
        if self.tile_id is None:
            self.tile_id = np.full(n, -1, dtype=np.int64)
        self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(-1)
        self.sigma2 = np.asarray(self.sigma2, dtype=np.float64).reshape(-1)
        if self.sigma2.size == 1 and n != 1:
            self.sigma2 = np.full(n, float(self.sigma2[0]))
        self.tile_id = np.asarray(self.tile_id, dtype=np.int64).reshape(-1)
        if self.tile_id.size == 1 and n != 1:
            self.tile_id = np.full(n, int(self.tile_id[0]), dtype=np.int64)
        lens = {len(self.mov_xy), len(self.confidence), len(self.sigma2), len(self.tile_id)}
        if lens != {n}:
            raise ValueError(
                "GCPSet arrays must all have N rows: "
                f"ref_xy {n}, mov_xy {len(self.mov_xy)}, confidence {len(self.confidence)}, "
                f"sigma2 {len(self.sigma2)}, tile_id {len(self.tile_id)}"
            )

    def __len__(self) -> int:
        return len(self.ref_xy)

    def subset(self, mask_or_idx) -> "GCPSet":
        """A new set with the points selected by a boolean mask or an index array."""
        sel = np.asarray(mask_or_idx)
        if sel.dtype != bool:
            sel = sel.astype(np.int64)
        return GCPSet(
            self.ref_xy[sel].copy(),
            self.mov_xy[sel].copy(),
            self.confidence[sel].copy(),
            self.sigma2[sel].copy(),
            self.tile_id[sel].copy(),
        )

    @classmethod
    def empty(cls) -> "GCPSet":
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64))

    @classmethod
    def concat(cls, sets: Sequence["GCPSet"]) -> "GCPSet":
        sets = [s for s in sets if s is not None]
        if not sets:
            return cls.empty()
        return cls(
            np.concatenate([s.ref_xy for s in sets]),
            np.concatenate([s.mov_xy for s in sets]),
            np.concatenate([s.confidence for s in sets]),
            np.concatenate([s.sigma2 for s in sets]),
            np.concatenate([s.tile_id for s in sets]),
        )

    @classmethod
    def from_match(
        cls,
        result,
        tile_offset_xy: tuple[float, float] = (0.0, 0.0),
        tile_id: int = -1,
        moving_offset_xy: tuple[float, float] | None = None,
    ) -> "GCPSet":
        """GCPs from a :class:`~ufm_coreg.matching.base.MatchResult` of one tile.

        The engine calls ``match(moving_tile, reference_tile)``, so ``keypoints0`` are moving-tile
        pixels and ``keypoints1`` reference-tile pixels. ``tile_offset_xy`` = (col, row) of the tile's
        top-left pixel on the work grid (``moving_offset_xy`` when the moving tile starts elsewhere).
        """
        off = np.asarray(tile_offset_xy, dtype=np.float64)
        moff = off if moving_offset_xy is None else np.asarray(moving_offset_xy, dtype=np.float64)
        n = len(result)
        sigma2 = result.sigma2 if result.sigma2 is not None else np.full(n, DEFAULT_SIGMA2)
        return cls(
            result.keypoints1 + off,
            result.keypoints0 + moff,
            np.clip(result.confidence, 0.0, 1.0),
            sigma2,
            np.full(n, tile_id, dtype=np.int64),
        )

    def displacement(self) -> np.ndarray:
        """(N, 2) ``mov_xy - ref_xy`` in work-grid pixels."""
        return self.mov_xy - self.ref_xy

    def weights(self) -> np.ndarray:
        """(N,) least-squares weights ``confidence / sigma2``.

        sigma2 is floored at ``SIGMA2_FLOOR`` = (0.05 px)²: below that, model error rather than
        measurement noise dominates, and a few very sharp points would otherwise outweigh the rest.
        """
        return self.confidence / np.maximum(self.sigma2, SIGMA2_FLOOR)

    def to_dict(self) -> dict:
        """Plain lists, JSON-serialisable."""
        return {
            "ref_xy": self.ref_xy.tolist(),
            "mov_xy": self.mov_xy.tolist(),
            "confidence": self.confidence.tolist(),
            "sigma2": self.sigma2.tolist(),
            "tile_id": self.tile_id.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "GCPSet":
        return cls(
            np.asarray(d["ref_xy"], dtype=np.float64).reshape(-1, 2),
            np.asarray(d["mov_xy"], dtype=np.float64).reshape(-1, 2),
            d.get("confidence"),
            d.get("sigma2"),
            d.get("tile_id"),
        )
