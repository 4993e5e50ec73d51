"""Readers for the image-pair collections the project trains and evaluates on.

They read from a data root (by default ``../shared/data`` next to the repository, or the folder in
the ``UFM_COREG_DATA`` environment variable) and never copy anything. Pixel convention: x = column,
y = row, 0-based.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "data_root",
    "SRIF_CATEGORIES",
    "SRIF_MODALITIES",
    "SrifPair",
    "srif_pairs",
    "srif_split",
]

#: SRIF categories and the modalities of (image 1, image 2)
SRIF_MODALITIES: dict[str, tuple[str, str]] = {
    "Optical-SAR": ("optical", "sar"),
    "Optical-Infrared": ("optical", "infrared"),
    "Optical-Depth": ("optical", "depth"),
    "Optical-Map": ("optical", "map"),
    "Optical-Optical": ("optical", "optical"),
    "Nighttime": ("night", "thermal"),
}
SRIF_CATEGORIES = list(SRIF_MODALITIES)

#: the project's validation split for SRIF: pairs 141-160 of every category (never trained on)
SRIF_VAL_RANGE = range(141, 161)


def data_root(required: bool = False) -> Path | None:
    """The shared data folder, or None when it is absent (tests skip then)."""
    env = os.environ.get("UFM_COREG_DATA")
    candidates = [Path(env)] if env else []
    here = Path(__file__).resolve().parent.parent
    candidates += [here.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"]
    for c in candidates:
        if c.is_dir():
            return c
    if required:
        raise FileNotFoundError(
            "shared data folder not found: set UFM_COREG_DATA or place it at ../shared/data"
        )
    return None


@dataclass
class SrifPair:
    """One SRIF pair: ``A`` (2×3) maps pixels of image1 to image2: ``[x2, y2] = A @ [x1, y1, 1]``."""

    category: str
    index: int
    path1: Path
    path2: Path
    A: np.ndarray
    modalities: tuple[str, str] = field(default=("optical", "optical"))

    @property
    def H(self) -> np.ndarray:
        """3×3 homography image1 → image2."""
        return np.vstack([self.A, [0.0, 0.0, 1.0]])

    def load(self, gray: bool = True) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        flag = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
        im1 = cv2.imread(str(self.path1), flag)
        im2 = cv2.imread(str(self.path2), flag)
        if im1 is None or im2 is None:
            raise FileNotFoundError(f"cannot read SRIF pair {self.category}/{self.index}")
        if not gray:
            im1, im2 = im1[..., ::-1].copy(), im2[..., ::-1].copy()
        return im1, im2


def srif_pairs(root: Path | None = None, categories: list[str] | None = None) -> list[SrifPair]:
    """All SRIF pairs found under ``root/srif`` (default: :func:`data_root`)."""
    root = Path(root) if root is not None else data_root(required=True)
    base = root / "srif" if (root / "srif").is_dir() else root
    out: list[SrifPair] = []
    for cat in categories or SRIF_CATEGORIES:
        d = base / cat
        if not d.is_dir():
            continue
        for gt in sorted(d.glob("gt_*.txt"), key=lambda p: int(re.findall(r"\d+", p.stem)[0])):
            i = int(re.findall(r"\d+", gt.stem)[0])
            p1, p2 = d / f"pair{i}_1.jpg", d / f"pair{i}_2.jpg"
            if p1.exists() and p2.exists():
                A = np.loadtxt(gt).reshape(2, 3)
                out.append(SrifPair(cat, i, p1, p2, A, SRIF_MODALITIES[cat]))
    return out


def srif_split(pairs: list[SrifPair], split: str) -> list[SrifPair]:
    """``train`` = pairs 1-140, ``val`` = 141-160 (the project's fixed split)."""
    if split == "val":
        return [p for p in pairs if p.index in SRIF_VAL_RANGE]
    if split == "train":
        return [p for p in pairs if p.index < SRIF_VAL_RANGE.start]
    raise ValueError(f"unknown split {split!r}; use 'train' or 'val'")
