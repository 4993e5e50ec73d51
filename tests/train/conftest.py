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


