"""Pairs with only relative geometry (a fundamental matrix) train with the epipolar + cycle loss."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from ufm_coreg.train.sources import build_source
from ufm_coreg.train.trainer import Trainer

from _ufm_train_helpers import make_cfg, textured


def test_fundamental_pairs_train(synth_root):
    folder = synth_root / "stereo"
    folder.mkdir()
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rectified: y2 = y1
    for i in (1, 2):
        im = textured(20 + i, (128, 160))
        cv2.imwrite(str(folder / f"pair{i}_1.png"), im)
        cv2.imwrite(str(folder / f"pair{i}_2.png"), np.roll(im, 5 * i, axis=1))  # a horizontal disparity
        np.savetxt(folder / f"gt_{i}.txt", F)
    src = build_source({"kind": "pair_folder", "path": "stereo", "modalities": ["optical", "optical"],
                        "geometry": "fundamental"}, synth_root)
    assert src.views[0].H_ab is None and src.views[0].F_ab is not None
    cfg = make_cfg(synth_root, "stage1", sources=[{"kind": "pair_folder", "path": "stereo",
                                                   "modalities": ["optical", "optical"], "geometry": "fundamental"}],
                   augment={"mirror_prob": 0, "flip_prob": 0, "rot90": False, "min_matches": 0})
    tr = Trainer(cfg, resume=False)
    pair = tr.data.batch(0)[0]
    assert pair.H_01 is None and pair.F_01 is not None
    # the transformed F still says "same row" for the shared crop map (x_b^T F' x_a = 0 on the rows)
    xa = np.array([10.0, 20.0, 1.0])
    xb = np.array([40.0, 20.0, 1.0])
    assert abs(xb @ pair.F_01 @ xa) < 1e-6
    before = {n: p.detach().clone() for n, p in tr.model.named_parameters()}
    stats = tr.train_step()
    assert np.isfinite(stats["loss_f"]) and stats["loss_c"] == 0.0
    changed = [n for n, p in tr.model.named_parameters() if not torch.equal(before[n], p.detach())]
    assert any(n.startswith("fine_") or n.startswith("backbone") for n in changed)
