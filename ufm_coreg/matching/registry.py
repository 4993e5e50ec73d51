"""Matchers by name: ``ufm``, ``classical``, ``structural``, ``sift``, ``orb``, ``akaze`` and ``auto``.

Every implementation is imported only when asked for, so this module is light (no torch, no cv2).
``auto`` picks by the modality pair: the classical matcher for same-modality and reflective band
pairs; for the other cross-modal pairs UFM when trained default weights are shipped (with its guided
re-matching it is measured ahead of the structural matcher on every such category, thermal and
infrared included); without default weights the structural (CFOG) matcher for every
such pair; the choice and its reason come from :func:`resolve_auto_matcher` so the engine can report
it.
"""
from __future__ import annotations

import logging

from ..config import MATCHERS
from ..errors import ConfigError
from ..modalities import modalities_with

__all__ = ["MATCHER_NAMES", "get_matcher", "resolve_auto_matcher", "scene_tile_options"]

log = logging.getLogger(__name__)

MATCHER_NAMES = MATCHERS  # one list for the config, the CLI, the QGIS enum and this registry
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

    UFM's scene tiles keep every match: the engine fits the scene's warp and filters the GCPs itself
    (a tile's matches need not follow one homography: relief, polynomial sensor geometry), and runs its
    own fallbacks (no second, structural hypothesis and no fine pass per tile: the guided lattice,
    thinned to what the fit can use, is the tile's density). Other matchers run as given."""
    options = dict(options)
    if name != "ufm":
        return options
    from .ufm import SCENE_TILE_OPTIONS

    for k, v in SCENE_TILE_OPTIONS.items():
        options.setdefault(k, v)
    if "guided_step" not in options:
        # guided re-matching at the density the fit can use (ufm_coreg.matching.guided.scene_guided_step)
        from .guided import TEMPLATE, scene_guided_step

        options["guided_step"] = scene_guided_step(n_tiles, tile_size, max_points,
                                                   int(options.get("guided_template", TEMPLATE)))
    return options


def _matcher_class(key: str):
    """The class of a registered matcher name (resolved, not ``auto``); None for an unknown name."""
    if key == "ufm":
        from .ufm import Matcher

        return Matcher
    if key == "classical":
        from .classical import ClassicalMatcher

        return ClassicalMatcher
    if key == "structural":
        from .structural import StructuralMatcher

        return StructuralMatcher
    if key in ("sift", "orb", "akaze"):
        from . import opencv

        return {"sift": opencv.SiftMatcher, "orb": opencv.OrbMatcher, "akaze": opencv.AkazeMatcher}[key]
    return None


def check_matcher_options(name: str, options) -> None:
    """Raise :class:`ConfigError` when ``options`` name a keyword the matcher ``name`` (resolved,
    not ``auto``) does not take; ``max_shift`` is accepted by all (the OpenCV ones ignore it)."""
    import inspect

    cls = _matcher_class(str(name).strip().lower())
    if cls is None or not options:
        return
    params = set(inspect.signature(cls.__init__).parameters) - {"self", "model", "device", "args", "kwargs"}
    params.add("max_shift")
    unknown = sorted(set(options) - params)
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
    if key in ("sift", "orb", "akaze") and "max_shift" in kw:
        log.debug("%s ignores max_shift", key)
        kw = {k: v for k, v in kw.items() if k != "max_shift"}
    return cls(**kw)
