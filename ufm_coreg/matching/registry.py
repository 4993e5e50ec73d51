"""Matchers by name: one table (:data:`MATCHER_TABLE`) of the ``ufm``, ``classical``, ``sift``, ``orb``,
``akaze`` and ``structural`` matchers, and ``auto``.

Each entry names the module and class of a matcher, the options a user may give it
(``--matcher-option``, ``matching.matcher_options``, the QGIS dialog), the third-party packages it
needs and its description; the config's and the CLI's ``--matcher`` choices, the QGIS enum and
:func:`check_matcher_options` derive from the table, so adding a matcher is one entry here and its
module. Every implementation is imported only when asked for, so this module is light (no torch, no
cv2).

``auto`` picks by the modality pair: the classical matcher for same-modality and reflective band
pairs; for the other cross-modal pairs UFM when trained default weights are shipped (with its guided
re-matching it is measured ahead of the structural matcher on every such category, thermal and
infrared included); without default weights the structural (CFOG) matcher for every
such pair; the choice and its reason come from :func:`resolve_auto_matcher` so the engine can report
it.
"""
from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass

from ..errors import ConfigError
from ..modalities import modalities_with

__all__ = ["MatcherEntry", "MATCHER_TABLE", "MATCHER_NAMES", "MATCHER_CHOICES", "get_matcher", "check_matcher_options",
           "resolve_auto_matcher", "scene_tile_options"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MatcherEntry:
    """One registered matcher: ``module`` (under :mod:`ufm_coreg.matching`) and ``cls`` its class;
    ``options`` the keywords a user may give it (``max_shift`` is accepted by every matcher);
    ``needs`` the third-party packages it imports; ``label`` the QGIS dialog's text;
    ``description`` one line for the documentation."""

    name: str
    module: str
    cls: str
    options: tuple
    needs: tuple
    label: str
    description: str


_OPENCV_OPTIONS = ("max_keypoints", "ratio", "mutual", "erode")
#: the registered matchers, in the order of the ``--matcher`` choices and the QGIS enum (after ``auto``)
MATCHER_TABLE = {e.name: e for e in (
    MatcherEntry("ufm", "ufm", "Matcher",
                 ("max_side", "threshold", "max_matches", "max_shift", "batch_size", "amp", "threads", "preset"),
                 ("torch", "cv2"), "ufm (learned)",
                 "the learned UFM network, template-refined, with its pair-level cascade as a preset "
                 "(ufm_coreg.matching.presets)"),
    MatcherEntry("classical", "classical", "ClassicalMatcher",
                 ("patch_size", "step", "max_shift", "search_radius", "representation", "sigma", "whiten",
                  "resample_iterations", "min_confidence", "min_valid", "sigma2_scale", "allow_inversion",
                  "global_whiten", "whiten_floor", "weighting", "masked_iterations"),
                 ("cv2", "scipy"), "classical (phase correlation)",
                 "sub-pixel phase correlation of gradient images on a lattice of patches"),
    MatcherEntry("sift", "opencv", "SiftMatcher", _OPENCV_OPTIONS, ("cv2",), "sift (OpenCV keypoints)",
                 "OpenCV SIFT keypoints, ratio-tested mutual nearest neighbours (a baseline)"),
    MatcherEntry("orb", "opencv", "OrbMatcher", _OPENCV_OPTIONS, ("cv2",), "orb (OpenCV keypoints)",
                 "OpenCV ORB keypoints (a baseline)"),
    MatcherEntry("akaze", "opencv", "AkazeMatcher", _OPENCV_OPTIONS, ("cv2",), "akaze (OpenCV keypoints)",
                 "OpenCV AKAZE keypoints (a baseline)"),
    MatcherEntry("structural", "structural", "StructuralMatcher",
                 ("template_size", "step", "max_shift", "search_radius", "orientations", "sigma", "cell_sigma",
                  "min_confidence", "min_valid"),
                 ("cv2",), "structural (oriented-gradient channels, SAR)",
                 "oriented-gradient (CFOG) template matching, for cross-modal pairs without UFM weights"),
)}
#: every ``--matcher`` name: ``auto`` and the registered matchers (the config, the CLI and the QGIS enum)
MATCHER_NAMES = ("auto",) + tuple(MATCHER_TABLE)
#: (name, label) of every ``--matcher`` choice, the QGIS enum's items in order
MATCHER_CHOICES = (("auto", "auto"),) + tuple((e.name, e.label) for e in MATCHER_TABLE.values())
#: modalities whose pairs the classical matcher aligns better than UFM (bands of reflected sunlight)
REFLECTIVE_BANDS = modalities_with("reflective")


def resolve_auto_matcher(modalities: tuple[str, str] | None = None) -> tuple[str, str]:
    """``(name, reason)`` for ``--matcher auto``.

    ``classical`` for a same-modality pair (optical-optical, SAR-SAR, ...) and for a pair of
    reflective optical bands (optical, NIR, SWIR: e.g. Sentinel-2 NIR -> red, Landsat SWIR -> red),
    where sub-pixel phase correlation on gradient images reaches hundredths to a few tenths of a pixel
    end to end (docs/benchmarks.md, scene benchmark). For every other cross-modal pair (SAR, thermal,
    infrared, depth, map, night against anything else): ``ufm`` when trained default weights are
    shipped (docs/MODEL.md "Choosing the matcher"); without default weights ``structural``, the
    oriented-gradient template matcher, for all of them (it is measured ahead of the classical matcher
    on every such category of the evaluation). Unknown modalities: ``ufm`` with
    weights, else ``classical``. Reads only ``ufm_coreg/weights/registry.json`` (no torch import, no
    hashing)."""
    from ..model.weights import REGISTRY_PATH, default_weights_available

    if not default_weights_available():
        if modalities is not None and len(set(modalities)) > 1 and not set(modalities) <= REFLECTIVE_BANDS:
            return "structural", (
                f"cross-modal pair ({modalities[0]}-{modalities[1]}) and no trained UFM default weights are shipped "
                f"({REGISTRY_PATH.name} 'default' is empty): the structural (oriented-gradient) matcher "
                f"(pass --matcher ufm --weights PATH to use your own UFM weights)"
            )
        return "classical", (
            f"no trained UFM default weights are shipped ({REGISTRY_PATH.name} 'default' is empty); "
            f"using the classical matcher (pass --matcher ufm --weights PATH to use your own UFM weights)"
        )
    if modalities is not None and len(set(modalities)) == 1:
        return "classical", (
            f"same-modality pair ({modalities[0]}-{modalities[1]}): sub-pixel phase correlation is more precise "
            f"than UFM there (pass --matcher ufm to use UFM anyway)"
        )
    if modalities is not None and set(modalities) <= REFLECTIVE_BANDS:
        return "classical", (
            f"reflective optical bands ({modalities[0]}-{modalities[1]}): sub-pixel phase correlation on gradient "
            f"images is more precise than UFM there (pass --matcher ufm to use UFM anyway)"
        )
    if modalities is not None:
        return "ufm", f"cross-modal pair ({modalities[0]}-{modalities[1]}) and trained UFM default weights are installed"
    return "ufm", "trained UFM default weights are installed"


def scene_tile_options(name: str, options: dict, n_tiles: int, tile_size: int, max_points: int) -> dict:
    """The options a matcher runs with in the engine's scene tiles, from the caller's ``options``.

    UFM's scene tiles run the ``"scene"`` preset (unless ``options`` name another preset): every
    match is kept (the engine fits the scene's warp and filters the GCPs itself; a tile's matches need
    not follow one homography: relief, polynomial sensor geometry), and the engine runs its own
    fallbacks (no hypothesis and no fine pass per tile: the guided lattice, thinned to what the fit
    can use, is the tile's density). The preset's ``guided_step`` is set from the tile plan
    (:func:`ufm_coreg.matching.guided.scene_guided_step`). Other matchers run as given."""
    options = dict(options)
    if name != "ufm":
        return options
    import dataclasses

    from .guided import scene_guided_step
    from .presets import resolve_preset

    preset = resolve_preset(options.get("preset", "scene"))
    step = scene_guided_step(n_tiles, tile_size, max_points, preset.guided_template)
    options["preset"] = dataclasses.replace(preset, guided_step=step)
    return options


def _matcher_class(key: str):
    """The class of a registered matcher name (resolved, not ``auto``); None for an unknown name."""
    entry = MATCHER_TABLE.get(key)
    if entry is None:
        return None
    return getattr(importlib.import_module(f"{__package__}.{entry.module}"), entry.cls)


def check_matcher_options(name: str, options) -> None:
    """Raise :class:`ConfigError` when ``options`` name a keyword the matcher ``name`` (resolved, not
    ``auto``) does not take (its entry's ``options``; ``max_shift`` is accepted by all, the OpenCV
    ones ignore it). For ``ufm`` a field of its preset is named as such, and ``preset`` must be a
    preset's name (or, from Python, a :class:`~ufm_coreg.matching.presets.MatcherPreset`)."""
    entry = MATCHER_TABLE.get(str(name).strip().lower())
    if entry is None or not options:
        return
    params = set(entry.options) | {"max_shift"}
    unknown = sorted(set(options) - params)
    if entry.name == "ufm":
        from .presets import PRESET_FIELDS, PRESETS, MatcherPreset

        fields = [u for u in unknown if u in PRESET_FIELDS]
        if fields:
            raise ConfigError(
                f"matcher option {fields[0]!r} is a field of the UFM matcher's preset, not an option: choose a "
                f"preset by name (preset={'|'.join(PRESETS)}) or, from Python, pass "
                f"preset=dataclasses.replace(PRESETS['scene'], {fields[0]}=...) (ufm_coreg.matching.ufm.PRESETS)")
        preset = options.get("preset")
        if "preset" in options and not (isinstance(preset, MatcherPreset) or preset in PRESETS):
            raise ConfigError(f"matcher option preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    if unknown:
        raise ConfigError(
            f"matcher {name} has no option {', '.join(repr(u) for u in unknown)}; its options: "
            f"{', '.join(sorted(params))}"
        )


def get_matcher(name: str, weights: str | None = None, device: str = "auto", **kw):
    """A matcher object by name. ``weights``/``device`` apply to ``ufm`` (``weights`` None = the
    registered ``default``); other keyword options go to the matcher's constructor. ``max_shift`` is
    accepted by ``ufm`` and ``classical`` and ignored (with a debug log) by the OpenCV baselines."""
    key = str(name).strip().lower()
    if key == "auto":
        key, reason = resolve_auto_matcher()
        log.info("matcher auto -> %s: %s", key, reason)
    cls = _matcher_class(key)
    if cls is None:
        raise ConfigError(f"unknown matcher {name!r}; use one of: {', '.join(MATCHER_NAMES)}")
    if key == "ufm":
        return cls.from_pretrained(weights or "default", device=device, **kw)
    if "max_shift" in kw and "max_shift" not in MATCHER_TABLE[key].options:
        log.debug("%s ignores max_shift", key)
        kw = {k: v for k, v in kw.items() if k != "max_shift"}
    return cls(**kw)
