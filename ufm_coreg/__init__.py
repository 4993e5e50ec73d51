"""ufm-coreg: automatic multi-modal co-registration of georeferenced rasters with UFM.

Public face only; heavy modules (torch, rasterio) load on first use::

    import ufm_coreg
    result = ufm_coreg.coregister("sar.tif", "optical.tif", output="aligned.tif")
    matcher = ufm_coreg.Matcher.from_pretrained()
"""
from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["coregister", "apply_solution", "Matcher", "MatcherPreset", "PRESETS", "CoregResult", "CoregConfig",
           "__version__"]

_LAZY = {
    "coregister": ("ufm_coreg.api", "coregister"),
    "apply_solution": ("ufm_coreg.api", "apply_solution"),
    "CoregResult": ("ufm_coreg.api", "CoregResult"),
    "CoregConfig": ("ufm_coreg.config", "CoregConfig"),
    "Matcher": ("ufm_coreg.matching.ufm", "Matcher"),
    "MatcherPreset": ("ufm_coreg.matching.presets", "MatcherPreset"),
    "PRESETS": ("ufm_coreg.matching.presets", "PRESETS"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ufm_coreg' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
