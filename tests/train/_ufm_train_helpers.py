"""Helpers for the training tests: a tiny model configuration, textured images, config builder."""
from __future__ import annotations

import numpy as np

#: a much reduced UFM (fast on CPU): 2 coarse layers (1 pair layer), 1 fine layer
TINY_OVERRIDES = {
    "modalities": ["optical", "sar", "nir"], "n_layers": 2, "n_pair_layers": 1, "d_model": 32, "n_heads": 4,
    "ffn_dim": 64, "assistant_dim": 32, "backbone_dims": [8, 16, 32], "fpn_dim": 16, "fine_dim": 16,
    "fine_heads": 2, "fine_layers": 1, "fine_pair_layers": 1, "fine_ffn_dim": 32, "fine_assistant_dim": 16,
}


def textured(seed: int, shape=(160, 160)) -> np.ndarray:
    """A uint8 image with blobs and edges at several scales (something to match)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros(shape, np.float32)
    for s in (3, 7, 15):
        n = rng.normal(size=shape).astype(np.float32)
        img += cv2.GaussianBlur(n, (0, 0), s) * s
    img = (img - img.min()) / (img.max() - img.min() + 1e-9)
    return (img * 255).astype(np.uint8)


def make_cfg(root, stage="stage1", sources=None, **sections):
    from ufm_coreg.train.config import deep_update, from_dict

    if sources is None:
        sources = [{"kind": "images", "paths": ["opt.png", "opt2.png"], "modality": "optical"}]
    d = {
        "stage": stage,
        "model": {"preset": "tiny", "overrides": dict(TINY_OVERRIDES)},
        "data": {"root": str(root), "crop": 64, "batch_size": 2, "sources": sources},
        "augment": {"min_matches": 4},
        "optim": {"lr": 1e-3, "weight_decay": 0.1, "warmup_steps": 0, "total_steps": 20},
        "run": {"out": str(root / "run"), "log_every": 1, "checkpoint_every_steps": 0,
                "checkpoint_every_minutes": 0, "threads": 1},
        "validation": {"sets": [], "at_start": False, "every_steps": 0},
    }
    return from_dict(deep_update(d, sections), "test")
