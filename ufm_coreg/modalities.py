"""The registry of image modalities, their pairs and their per-modality normalisation.

A modality is a name (``optical``, ``sar``, ...). A *pair* of two different modalities has a canonical
key ``"<a>-<b>"`` with ``a`` before ``b`` in registry order, so ``("sar", "optical")`` and
``("optical", "sar")`` share the key ``"optical-sar"``. The UFM model keeps one same-modal (X-X)
assistant per modality and one cross-modal (X-Y) assistant per pair key.

Normalisation turns any raster tile (uint8, uint16, float dB, linear backscatter, ...) into float32 in
[0, 1] with a robust percentile stretch; SAR in linear power is first converted to dB.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from .errors import ModalityError

__all__ = [
    "Modality",
    "MODALITIES",
    "modalities_with",
    "known_modalities",
    "get_modality",
    "pair_key",
    "all_pair_keys",
    "normalize",
    "guess_modality",
]


@dataclass(frozen=True)
class Modality:
    name: str
    description: str
    #: percentiles used for the robust stretch
    low_pct: float = 1.0
    high_pct: float = 99.0
    #: convert linear power to dB before stretching when the data look linear
    log_if_linear: bool = False
    #: a band of reflected sunlight (optical, NIR, SWIR): pairs of such bands share edges closely enough
    #: for sub-pixel phase correlation (``--matcher auto`` picks the classical matcher), and their clouds
    #: and haze are bright, so the default cloud screen runs on them
    reflective: bool = False
    #: optical-family band (reflective or an infrared photograph): band pairs among them share geometry
    #: and most edges, so the smallest correction worth applying is lower (``geo.quality.systematic_floor``)
    optical_family: bool = False
    #: clouds show bright in this modality: an explicitly requested cloud screen may run on it
    bright_clouds: bool = False
    #: side-looking radar (speckle, layover): UFM's pair-level search tries its structural and scale
    #: hypotheses on pairs with such a side
    radar: bool = False
    #: clouds show cold (dark) in this modality: the cloud screen masks its cold pixels, and against a
    #: reflective band the default screen runs where the one is bright and the other cold
    #: (:mod:`ufm_coreg.geo.masks`)
    cold_clouds: bool = False


_REFLECTIVE = dict(reflective=True, optical_family=True, bright_clouds=True)
MODALITIES: dict[str, Modality] = {
    m.name: m
    for m in (
        Modality("optical", "visible bands (RGB, panchromatic, red, green, blue)", **_REFLECTIVE),
        Modality("sar", "synthetic aperture radar backscatter (dB or linear)", 1.0, 99.0, True, radar=True),
        Modality("nir", "near infrared (Landsat B5, Sentinel-2 B8/B8A)", **_REFLECTIVE),
        Modality("swir", "short-wave infrared (Landsat B6/B7, Sentinel-2 B11/B12)", **_REFLECTIVE),
        Modality("thermal", "thermal infrared (Landsat B10/B11)", cold_clouds=True),
        Modality("infrared", "infrared photographs of unknown band (SRIF Optical-Infrared)",
                 optical_family=True, bright_clouds=True),
        Modality("depth", "depth or elevation rendered as an image"),
        Modality("map", "rendered maps"),
        Modality("night", "night-time visible imagery", bright_clouds=True),
    )
}


def modalities_with(trait: str) -> frozenset[str]:
    """The names of the modalities that have ``trait`` (a boolean field of :class:`Modality`)."""
    if trait not in {"reflective", "optical_family", "bright_clouds", "radar", "cold_clouds"}:
        raise ValueError(f"unknown modality trait {trait!r}")
    return frozenset(name for name, m in MODALITIES.items() if getattr(m, trait))


def known_modalities() -> list[str]:
    return list(MODALITIES)


def get_modality(name: str) -> Modality:
    key = str(name).strip().lower()
    if key not in MODALITIES:
        raise ModalityError(
            f"unknown modality {name!r}; use one of: {', '.join(MODALITIES)}"
        )
    return MODALITIES[key]


def pair_key(a: str, b: str) -> str:
    """Canonical name of the pair assistant for modalities ``a`` and ``b`` (order-free)."""
    ma, mb = get_modality(a).name, get_modality(b).name
    if ma == mb:
        return ma
    order = list(MODALITIES)
    x, y = sorted((ma, mb), key=order.index)
    return f"{x}-{y}"


def all_pair_keys(names: list[str] | None = None) -> list[str]:
    names = names if names is not None else known_modalities()
    return [pair_key(a, b) for a, b in combinations(names, 2)]


def normalize(image: np.ndarray, modality: str, valid: np.ndarray | None = None) -> np.ndarray:
    """Return a float32 single-band image in [0, 1].

    ``image`` is H×W or H×W×C of any numeric dtype; C > 1 is averaged to one band. Pixels that are not
    finite or where ``valid`` is False are excluded from the statistics and set to 0.
    """
    mod = get_modality(modality)
    img = np.asarray(image)
    if img.ndim == 3:
        img = img.astype(np.float32).mean(axis=2)
    elif img.ndim != 2:
        raise ValueError(f"expected an H×W or H×W×C image, got shape {img.shape}")
    img = img.astype(np.float32, copy=True)
    ok = np.isfinite(img)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if not ok.any():
        return np.zeros(img.shape, np.float32)
    vals = img[ok]
    if mod.log_if_linear and vals.min() >= 0 and np.percentile(vals, 99) > 0:
        # linear power/amplitude (non-negative, heavy tail) -> dB
        if np.percentile(vals, 99.9) / max(np.percentile(vals, 50), 1e-12) > 20:
            img = 10.0 * np.log10(np.maximum(img, 1e-6))
            vals = img[ok]
    lo, hi = np.percentile(vals, [mod.low_pct, mod.high_pct])
    if not np.isfinite(lo) or not np.isfinite(hi) or hi - lo < 1e-12:
        out = np.zeros(img.shape, np.float32)
    else:
        out = np.clip((img - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
    out[~ok] = 0.0
    return out


_NAME_HINTS = [
    (re.compile(r"(^|[^a-z])(s1[ab]?|sar|vv|vh|hh|hv|grd|slc|sentinel-?1|uavsar|pauli)([^a-z]|$)", re.I), "sar"),
    (re.compile(r"(^|[^a-z0-9])(b0?8a?|nir)([^a-z0-9]|$)", re.I), "nir"),
    (re.compile(r"(^|[^a-z0-9])(b1[12]|b0?[67]|swir)([^a-z0-9]|$)", re.I), "swir"),
    (re.compile(r"(^|[^a-z0-9])(b10|thermal|tir|lwir)([^a-z0-9]|$)", re.I), "thermal"),
    (re.compile(r"(^|[^a-z])(dem|dsm|depth)([^a-z]|$)", re.I), "depth"),
]


def guess_modality(
    sample: np.ndarray | None = None,
    name: str | None = None,
    band_description: str | None = None,
) -> tuple[str, str]:
    """Guess a modality from a data sample, a file name and a band description.

    Returns ``(modality, reason)``. The guess is a heuristic: callers write it and its reason to the
    report and let the user override it.
    """
    for text, what in ((band_description, "band description"), (name, "file name")):
        if text:
            for pattern, mod in _NAME_HINTS:
                if pattern.search(str(text)):
                    return mod, f"{what} {text!r} suggests {mod}"
    if sample is not None:
        arr = np.asarray(sample)
        if np.issubdtype(arr.dtype, np.floating):
            vals = arr[np.isfinite(arr)]
            if vals.size:
                med = float(np.median(vals))
                if vals.min() < 0 and -40.0 <= med <= 5.0:
                    return "sar", f"floating-point values with median {med:.1f} look like backscatter in dB"
    return "optical", "no hint in the name or the data; assuming optical (override with a modality option)"
