"""Build the matchers the evaluation compares, by name.

``sift``, ``orb``, ``akaze``: :mod:`ufm_coreg.matching.opencv`; ``classical``: the engine's matcher
(:class:`ufm_coreg.matching.classical.ClassicalMatcher`) with a search range wide enough for the
evaluation sets (``max_shift`` 64 px: the product regime leaves up to 30 px of shift plus the
displacement of a 5° rotation at the image edges); ``structural``: the engine's oriented-gradient
(CFOG) template matcher (:class:`ufm_coreg.matching.structural.StructuralMatcher`), same search range;
``ufm``: the learned matcher, through the matcher
registry when it exists.
"""
from __future__ import annotations

import logging

from ..errors import ConfigError, UfmError

__all__ = ["MATCHER_NAMES", "build_matcher"]

log = logging.getLogger(__name__)

MATCHER_NAMES = ("ufm", "classical", "structural", "sift", "orb", "akaze")
#: accepted by :func:`build_matcher` but not evaluated by default: ``ufm-net`` is the UFM matcher
#: without guided re-matching (the network's matches, template-refined), to show what the network
#: itself contributes
EXTRA_MATCHER_NAMES = ("ufm-net",)


def build_matcher(name: str, weights: str | None = None, device: str = "auto", classical_max_shift: float = 64.0,
                  ufm_max_side: int | None = None, ufm_options: dict | None = None):
    """Return a matcher instance for ``name`` (``ufm_max_side``: the UFM network's input side, None =
    the matcher's default, 0 = full size; ``ufm_options``: further keyword options of the UFM matcher,
    e.g. ``{"max_matches": 500}`` or ``{"preset": dataclasses.replace(PRESETS["pair"], guided_step=24)}``;
    ``ufm-net`` is that preset without guided re-matching).

    Raises :class:`~ufm_coreg.errors.ConfigError` for an unknown name and lets the UFM loader's
    :class:`~ufm_coreg.errors.WeightsError` through (the CLI turns it into a skip with a reason).
    """
    key = name.strip().lower()
    if key == "sift":
        from ..matching.opencv import SiftMatcher

        return SiftMatcher()
    if key == "orb":
        from ..matching.opencv import OrbMatcher

        return OrbMatcher()
    if key == "akaze":
        from ..matching.opencv import AkazeMatcher

        return AkazeMatcher()
    if key == "classical":
        from ..matching.classical import ClassicalMatcher

        return ClassicalMatcher(max_shift=classical_max_shift)
    if key == "structural":
        from ..matching.structural import StructuralMatcher

        return StructuralMatcher(max_shift=classical_max_shift)
    opts = dict(ufm_options or {})
    if ufm_max_side is not None:
        opts["max_side"] = int(ufm_max_side) or None
    if key == "ufm":
        return _build_ufm(weights, device, **opts)
    if key == "ufm-net":
        import dataclasses

        from ..matching.presets import resolve_preset

        preset = dataclasses.replace(resolve_preset(opts.get("preset", "pair")), guided=False)
        return _build_ufm(weights, device, **{**opts, "preset": preset})
    raise ConfigError(f"unknown matcher {name!r}; use one of {', '.join(MATCHER_NAMES + EXTRA_MATCHER_NAMES)}")


def _build_ufm(weights: str | None, device: str, **options):
    from ..matching.ufm import Matcher

    return Matcher.from_pretrained(weights or "default", device=device, **options)
