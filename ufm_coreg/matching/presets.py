"""The UFM matcher's pair-level cascade as named presets.

The network's matches of a pair go through a cascade of pair-level steps before they are returned:
template refinement, guided re-matching around the pair's homography, verification against it, the
recheck of one-modality pairs, the scale and structural hypotheses and the fine pass
(docs/MODEL.md, "The matcher around the network"). Which of them run, and with which numbers, is a
:class:`MatcherPreset`; the caller chooses one by name (``Matcher(model, preset="scene")``) or
passes its own::

    import dataclasses
    from ufm_coreg.matching.ufm import Matcher, PRESETS

    matcher = Matcher(model, preset=dataclasses.replace(PRESETS["pair"], recheck=None))

``"pair"`` (the default) is the full cascade, for a pair matched by itself (the evaluation, the
engine's pair-level search); ``"scene"`` is what the engine's scene tiles run: every match is kept
(no verification against one homography: the engine fits the scene's warp and filters the GCPs
itself), no hypothesis, no recheck and no fine pass, the tiles are not cut to their valid areas
(both lie on the reference grid), and the guided pass runs as the scene benchmarks measured it
(every pass that moves the model, the per-template FFT search). The engine also sets the scene
preset's ``guided_step`` from its tile plan (:func:`ufm_coreg.matching.registry.scene_tile_options`).

This module is light (no torch, no cv2): the matcher registry and the config checks read it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

from ..errors import ConfigError
from .guided import FINE_RADIUS, FINE_STEP, FINE_TEMPLATE, STEP as GUIDED_STEP, TEMPLATE as GUIDED_TEMPLATE, VERIFY_PX

__all__ = ["MatcherPreset", "PRESETS", "PRESET_FIELDS", "resolve_preset", "describe_preset", "split_options",
           "HYPOTHESIS_SIDES", "RECHECK_SIDES", "RECHECK_STRUCTURAL", "HYPOTHESIS_MAX_SHIFT", "HYPOTHESIS_GATE", "CROP_MARGIN",
           "GUIDED_SETTLE", "FINE_SETTLE_PX"]

#: the longer sides of the scale hypotheses' network inputs: around the training crops' size
#: (112-192 px); on the S1↔S2 validation crops one side alone rescued a pair or not by chance, the
#: four together did as well there and best on crops moved 24 px further (docs/MODEL.md)
HYPOTHESIS_SIDES = (224, 192, 160, 128)
#: the recheck's network input sides: the scale hypotheses' and 512, which lets the network see more
#: of a large image than the default 384-px input (docs/MODEL.md)
RECHECK_SIDES = (512,) + HYPOTHESIS_SIDES
#: whether the recheck also runs the structural hypothesis: on the 20 SRIF Optical-Optical validation
#: pairs (seed 0) the structural set won none of the 11 rechecks, the network at RECHECK_SIDES every
#: one the first set did not keep, so without it every result is the same for 0.71-0.97 (median
#: 0.86) of a rechecked pair's time (experiments/results/pair_speed_2026-12-24.md)
RECHECK_STRUCTURAL = False
#: the structural hypothesis's global shift search (px): on the S1↔S2 validation crops moved 24 px
#: further, 32 px found more pairs than the structural matcher's own 16 px and than 48 px (docs/MODEL.md)
HYPOTHESIS_MAX_SHIFT = 32.0
#: the hypotheses are skipped on a pair whose guided lattice agrees with one homography at 3 px on at
#: least this fraction of its templates: a model the templates confirm that widely is what the
#: hypotheses would find again
HYPOTHESIS_GATE = 0.25
#: the guided pass stops after a pass whose templates agree with one homography at 3 px on at least
#: this fraction of the lattice (counted as the hypothesis gate counts): the pass around the model it
#: gives would find the same templates, and the fine pass refines the model after it; on the
#: scene-disjoint subset 0.25 stopped it on 11 of 17 pairs for no gain in the median time and lost
#: Optical-Infrared AUC@3 (docs/MODEL.md, "Speed")
GUIDED_SETTLE = 0.5
#: the fine pass stops after a pass whose model moves no corner of the reference by this many px
#: from the one it resampled by (the guided pass's own rule, 0.5 px): the next pass would repeat it
FINE_SETTLE_PX = 0.5
#: ``crop_to_valid`` cuts off invalid margins wider than this many px and keeps narrower ones: the
#: training pairs' relative shift (``rel_shift_px`` of the stage configs)
CROP_MARGIN = 24


def _scope(value, name: str, allowed=("sar", "always")) -> str | None:
    """A scope (a hypothesis's: ``"sar"`` or ``"always"``; the recheck's: ``"same-modality"``) or
    None (also ``"none"``, ``"never"``)."""
    value = None if value in ("none", "never") else value
    if value is not None and value not in allowed:
        raise ConfigError(f"{name} must be {', '.join(repr(a) for a in allowed)} or None, got {value!r}")
    return value


def _sides(value, name: str = "hypothesis_sides") -> tuple[int, ...]:
    """One side, several (a sequence or text such as ``"224,192"``), or none (None, ``"none"``,
    empty) -> a tuple of whole pixel counts >= 16."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "none")):
        return ()
    items = value.split(",") if isinstance(value, str) else (value if isinstance(value, (list, tuple)) else [value])
    message = f"{name} must be whole numbers of pixels >= 16 (e.g. 224,192), got {value!r}"
    return tuple(int(_pixels(v, lambda f: f >= 16 and f.is_integer(), message)) for v in items)


def _pixels(value, ok, message: str) -> float:
    """``value`` as a float number of pixels for which ``ok`` holds, else a ConfigError(``message``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(message) from None
    if not ok(v):
        raise ConfigError(message)
    return v


@dataclass(frozen=True)
class MatcherPreset:
    """The pair-level cascade of the UFM matcher, field by field in the order the steps run (each
    step in :class:`~ufm_coreg.matching.ufm.Matcher`'s doc). Sizes are pixels; a scope says on which
    pairs a step runs: ``"sar"`` (a pair with a SAR side), ``"always"``, or None (never; ``"none"``
    and ``"never"`` are read as None). Values are checked and normalised when the preset is made."""

    # --- the images given to the network ---
    crop_to_valid: bool = True  # cut invalid margins wider than crop_margin off (matches moved back)
    crop_margin: int = CROP_MARGIN  # widest invalid margin kept (px, >= 0)
    common_scale: bool = True  # shrink both images by one factor (the larger's longer side to max_side)
    # --- template refinement of the network's matches (network scale) ---
    refine: str | None = "structure"  # "structure": CFOG template NCC (sub-pixel, sigma²); None: as given
    refine_template: int = 48  # refinement template side (px, >= 8)
    refine_radius: int = 4  # refinement search radius around the network's match (px, >= 1)
    # --- guided re-matching around the homography of the network's matches (full size) ---
    guided: bool = True  # off: no recheck, hypotheses or fine pass either
    guided_template: int = GUIDED_TEMPLATE  # guided template side (px)
    guided_step: int = GUIDED_STEP  # guided lattice step (px); scene tiles: set from the tile plan
    guided_settle: float | None = GUIDED_SETTLE  # no further pass at this lattice agreement; None: never
    box_search: bool = True  # guided/fine templates searched by integral images (FFT's to float rounding)
    # --- verification of each candidate set ---
    verify_px: float | None = VERIFY_PX  # keep matches this close to the pair's homography; None: all
    # --- recheck of one-modality pairs by local phase correlation ---
    recheck: str | None = "same-modality"  # not confirmed: the network at recheck_sides; None: never
    recheck_sides: tuple = RECHECK_SIDES  # the recheck's scale hypotheses' input sides (px, >= 16)
    recheck_structural: bool = RECHECK_STRUCTURAL  # the recheck also runs the structural hypothesis
    # --- hypotheses: further candidate sets; the most matches on one homography at 3 px wins ---
    structural_hypothesis: str | None = "sar"  # scope of the structural matcher's set (same-size pairs)
    hypothesis_max_shift: float = HYPOTHESIS_MAX_SHIFT  # its global shift search (px, >= 0)
    scale_hypothesis: str | None = "sar"  # scope of the network's sets at hypothesis_sides
    hypothesis_sides: tuple = HYPOTHESIS_SIDES  # the scale hypotheses' input sides (px, >= 16)
    hypothesis_gate: float | None = HYPOTHESIS_GATE  # skip them at this guided agreement; None: never
    # --- fine pass on the final set (with guided only) ---
    fine_template: int | None = FINE_TEMPLATE  # fine template side (px); None: off
    fine_step: int = FINE_STEP  # fine lattice step (px)
    fine_radius: int = FINE_RADIUS  # fine search radius (px)
    fine_settle_px: float | None = FINE_SETTLE_PX  # no second pass when the first moves the model less; None: never

    def __post_init__(self):
        s = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - normalising a frozen instance
        if self.refine not in (None, "none", "structure"):
            raise ConfigError(f"refine must be 'structure' or None, got {self.refine!r}")
        s("refine", None if self.refine in (None, "none") else self.refine)
        s("refine_template", int(self.refine_template))
        s("refine_radius", int(self.refine_radius))
        if self.refine_template < 8 or self.refine_radius < 1:
            raise ConfigError("refine_template must be >= 8 px and refine_radius >= 1 px")
        s("guided", bool(self.guided))
        if self.guided:
            from .structural import StructuralMatcher

            StructuralMatcher(template_size=self.guided_template, step=self.guided_step)  # checks the two settings
        s("guided_template", int(self.guided_template))
        s("guided_step", int(self.guided_step))
        settle = None if self.guided_settle in ("none", "never") else self.guided_settle
        s("guided_settle", None if settle is None else _pixels(
            settle, lambda v: 0 < v <= 1, f"guided_settle must be a fraction in (0, 1] or None, got {settle!r}"))
        s("box_search", bool(self.box_search))
        s("verify_px", None if self.verify_px is None else _pixels(
            self.verify_px, lambda v: v > 0,
            f"verify_px must be a positive number of pixels or None, got {self.verify_px!r}"))
        s("recheck", _scope(self.recheck, "recheck", ("same-modality",)))
        s("recheck_sides", _sides(self.recheck_sides, "recheck_sides"))
        s("recheck_structural", bool(self.recheck_structural))
        s("structural_hypothesis", _scope(self.structural_hypothesis, "structural_hypothesis"))
        s("hypothesis_max_shift", _pixels(self.hypothesis_max_shift, lambda v: v >= 0,
                                          f"hypothesis_max_shift must be >= 0 px, got {self.hypothesis_max_shift!r}"))
        s("scale_hypothesis", _scope(self.scale_hypothesis, "scale_hypothesis"))
        s("hypothesis_sides", _sides(self.hypothesis_sides))
        gate = None if self.hypothesis_gate in ("none", "never") else self.hypothesis_gate
        s("hypothesis_gate", None if gate is None else _pixels(
            gate, lambda v: 0 < v <= 1, f"hypothesis_gate must be a fraction in (0, 1] or None, got {gate!r}"))
        fine = None if self.fine_template in ("none", "never") else self.fine_template
        if fine is not None:
            from .structural import StructuralMatcher

            # the structural matcher's checks of the three settings (one-line ConfigErrors)
            StructuralMatcher(template_size=fine, step=self.fine_step, search_radius=self.fine_radius)
            fine = int(fine)
        s("fine_template", fine)
        s("fine_step", int(self.fine_step))
        s("fine_radius", int(self.fine_radius))
        settle = None if self.fine_settle_px in ("none", "never") else self.fine_settle_px
        s("fine_settle_px", None if settle is None else _pixels(
            settle, lambda v: v > 0, f"fine_settle_px must be a positive number of pixels or None, got {settle!r}"))
        s("crop_to_valid", bool(self.crop_to_valid))
        s("crop_margin", int(_pixels(self.crop_margin, lambda v: v >= 0 and float(v).is_integer(),
                                     f"crop_margin must be a whole number of pixels >= 0, got {self.crop_margin!r}")))
        s("common_scale", bool(self.common_scale))

    def __str__(self) -> str:
        return describe_preset(self)


#: the named presets (module doc)
PRESETS = {
    "pair": MatcherPreset(),
    "scene": MatcherPreset(verify_px=None, structural_hypothesis=None, scale_hypothesis=None, recheck=None,
                           fine_template=None, crop_to_valid=False, guided_settle=None, box_search=False),
}
#: the names of a preset's fields (the cascade's settings; not options of the matcher's constructor)
PRESET_FIELDS = tuple(f.name for f in fields(MatcherPreset))


def resolve_preset(preset) -> MatcherPreset:
    """A :class:`MatcherPreset` from a name in :data:`PRESETS` or a preset (returned as it is)."""
    if isinstance(preset, MatcherPreset):
        return preset
    if isinstance(preset, str) and preset.strip().lower() in PRESETS:
        return PRESETS[preset.strip().lower()]
    raise ConfigError(f"unknown matcher preset {preset!r}; use one of {', '.join(PRESETS)} "
                      "or a ufm_coreg.matching.ufm.MatcherPreset")


def describe_preset(preset: MatcherPreset) -> str:
    """The preset as its name, or as the nearest named preset and the fields that differ from it
    (``"scene (guided_step=64)"``)."""
    best = None
    for name, named in PRESETS.items():
        diff = [f"{k}={getattr(preset, k)!r}" for k in PRESET_FIELDS if getattr(preset, k) != getattr(named, k)]
        if best is None or len(diff) < len(best[1]):
            best = (name, diff)
    name, diff = best
    return f"{name} ({', '.join(diff)})" if diff else name


def split_options(options: dict, base="pair") -> dict:
    """Keyword options for :class:`~ufm_coreg.matching.ufm.Matcher` from a flat mapping that may
    also name preset fields (research scripts' command lines): the preset fields go into
    ``dataclasses.replace`` of ``base`` (or of ``options["preset"]``), the rest stay as they are."""
    options = dict(options)
    toggles = {k: options.pop(k) for k in list(options) if k in PRESET_FIELDS}
    preset = resolve_preset(options.pop("preset", base))
    return {**options, "preset": dataclasses.replace(preset, **toggles) if toggles else preset}
