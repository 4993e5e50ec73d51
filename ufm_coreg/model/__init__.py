"""UFM network (torch): config, model, weights contract. Importing this module imports torch.

``UFMConfig.preset("tiny")`` -> ``UFM(cfg)``; ``save_weights`` / ``load_weights`` implement the
weights contract of DESIGN.md. See :mod:`ufm_coreg.model.network` for the forward contract.
"""
from __future__ import annotations

from .config import PRESETS, UFMConfig
from .network import UFM
from .weights import FORMAT_VERSION, load_weights, save_weights, sha256_file

__all__ = ["UFMConfig", "PRESETS", "UFM", "save_weights", "load_weights", "sha256_file", "FORMAT_VERSION"]
