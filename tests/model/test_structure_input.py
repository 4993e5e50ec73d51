"""Structure input (``UFMConfig.input_features = "structure"``): the torch CFOG equals the
structural matcher's numpy CFOG, is blind to contrast inversion and gain, and survives a weights
round trip; an unknown input kind is refused."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")

from ufm_coreg.errors import ConfigError  # noqa: E402
from ufm_coreg.matching.structural import cfog_features  # noqa: E402
from ufm_coreg.model import UFM, UFMConfig, load_weights, save_weights  # noqa: E402
from ufm_coreg.model.structure import StructureInput  # noqa: E402


def _scene(h=72, w=88, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)


def test_torch_cfog_equals_numpy_cfog_inside_the_border():
    img = _scene()
    ref = cfog_features(img)
    got = StructureInput()(torch.from_numpy(img)[None, None])[0].numpy()
    assert got.shape == ref.shape == (9, 72, 88)
    # borders differ (replicate padding here, OpenCV's reflect there); the interior is the same field
    assert np.abs(got - ref)[:, 4:-4, 4:-4].max() < 1e-3
    assert np.abs(ref).mean() > 0.1  # a field, not zeros
    norm = np.sqrt((got**2).sum(0))
    assert norm.max() <= 1.0 + 1e-5 and np.median(norm) > 0.9  # unit length per pixel (floor aside)


def test_blind_to_contrast_inversion_and_gain():
    img = torch.from_numpy(_scene(seed=1))[None, None]
    s = StructureInput()
    base = s(img)
    assert torch.allclose(s(1.0 - img), base, atol=1e-5)  # inverted contrast (e.g. SAR vs optical)
    assert torch.allclose(s(0.2 * img + 0.5), base, atol=1e-4)  # another gain and offset
    other = s(torch.from_numpy(_scene(seed=2))[None, None])
    assert (other - base).abs().mean() > 0.1  # a different scene is a different field


def test_structure_model_round_trip_and_refusal(tmp_path):
    torch.manual_seed(0)
    cfg = UFMConfig.preset("tiny", modalities=("optical", "sar"), input_features="structure")
    assert cfg.input_channels == 9 and UFMConfig.preset("tiny").input_channels == 1
    m = UFM(cfg).eval()
    assert m.backbone.stem[0].in_channels == 9
    path = tmp_path / "w.pt"
    save_weights(path, m)
    loaded = load_weights(path)
    assert loaded.cfg.input_features == "structure"
    x0, x1 = torch.rand(1, 1, 48, 48), torch.rand(1, 1, 48, 48)
    a = m.match(x0, x1, ("optical", "sar"), threshold=0.0)
    b = loaded.match(x0, x1, ("optical", "sar"), threshold=0.0)
    assert len(a["kpts0"]) > 0 and torch.equal(a["kpts1"], b["kpts1"])
    with pytest.raises(ConfigError, match="input_features must be one of"):
        UFMConfig.preset("tiny", input_features="gradients")
    with pytest.raises(ValueError, match=r"\[B, 1, H, W\]"):
        m.match(torch.rand(1, 3, 48, 48), x1, ("optical", "sar"))
