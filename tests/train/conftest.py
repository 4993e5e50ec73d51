"""Fixtures of the training tests (helpers live in _ufm_train_helpers.py)."""
from __future__ import annotations

import numpy as np
import pytest

from _ufm_train_helpers import textured


@pytest.fixture
def synth_root(tmp_path):
    """Folder with an optical image, a 'sar' image and a co-registered optical/sar pair."""
    import cv2

    opt = textured(1)
    cv2.imwrite(str(tmp_path / "opt.png"), opt)
    sar = (255 - opt).astype(np.uint8)  # inverted contrast: a crude other modality on the same grid
    cv2.imwrite(str(tmp_path / "sar.png"), sar)
    cv2.imwrite(str(tmp_path / "opt2.png"), textured(2))
    return tmp_path




@pytest.fixture(scope="session")
def recipe_data(shared_data):
    """{recipe name: (config, TrainData)} of the three packaged recipes, built once for the tests that
    check which files they read."""
    from ufm_coreg.train.config import load_config
    from ufm_coreg.train.data import TrainData

    out = {}
    for name in ("stage1", "stage2", "stage3"):
        cfg = load_config(name)
        out[name] = (cfg, TrainData.from_config(cfg, shared_data))
    return out
