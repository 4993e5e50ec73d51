"""UFM network (torch): config, model, weights contract.

``UFMConfig.preset("tiny")`` -> ``UFM(cfg)``; ``save_weights`` / ``load_weights`` implement the
weights contract of DESIGN.md; :mod:`ufm_coreg.model.network` documents the forward contract.
Attributes load lazily, so ``ufm_coreg.model.config`` and ``ufm_coreg.model.weights`` (registry
look-ups) can be imported without importing torch.
"""
from __future__ import annotations

import importlib

__all__ = ["UFMConfig", "PRESETS", "UFM", "save_weights", "load_weights", "sha256_file", "FORMAT_VERSION"]

_LAZY = {
    "UFMConfig": ".config",
    "PRESETS": ".config",
    "UFM": ".network",
    "save_weights": ".weights",
    "load_weights": ".weights",
    "sha256_file": ".weights",
    "FORMAT_VERSION": ".weights",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ufm_coreg.model' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
