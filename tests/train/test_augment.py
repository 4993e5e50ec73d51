"""Augmentation: intensity/SAR simulation switches leave geometry alone; determinism; masking range."""
from __future__ import annotations

import numpy as np

from ufm_coreg.train.augment import AugmentConfig, Augmenter
from ufm_coreg.train.sources import build_source


def _view(root):
    return build_source({"kind": "images", "paths": ["opt.png"], "modality": "optical"}, root).views[0]


def test_sar_simulation_switch(synth_root):
    v = _view(synth_root)
    aug = Augmenter(AugmentConfig(mask_prob=0.0))
    plain = aug.make_pair(v, np.random.default_rng(5), (96, 96))
    sim = aug.make_pair(v, np.random.default_rng(5), (96, 96), ("optical", "sar"), simulate="b")
    np.testing.assert_array_equal(plain.gt_j, sim.gt_j)
    np.testing.assert_allclose(plain.H_01, sim.H_01)
    np.testing.assert_allclose(plain.image0, sim.image0)
    assert sim.modalities == ("optical", "sar")
    assert 0.0 <= sim.image1.min() and sim.image1.max() <= 1.0
    # speckle: the simulated image is much rougher than the optical one at pixel scale
    rough = lambda x: np.abs(np.diff(x, axis=1)).mean()
    assert rough(sim.image1) > 2 * rough(plain.image1)


def test_source_simulate_flag(synth_root):
    s = build_source({"kind": "images", "paths": ["opt.png"], "modality": "optical", "simulate_sar": "b"}, synth_root)
    assert s.modalities == ("optical", "sar") and s.simulate_sar == "b"
    assert s.views[0].modalities == ("optical", "optical")  # raw data are normalised as optical


def test_deterministic_and_mask_fraction(synth_root):
    v = _view(synth_root)
    aug = Augmenter(AugmentConfig(mask_prob=1.0, mask_fraction=(0.2, 0.4)))
    a = aug.make_pair(v, np.random.default_rng(9), (64, 128))
    b = aug.make_pair(v, np.random.default_rng(9), (64, 128))
    np.testing.assert_array_equal(a.image0, b.image0)
    np.testing.assert_array_equal(a.gt_j, b.gt_j)
    n = a.masked0.size
    for m in (a.masked0, a.masked1):
        assert 0.2 * n <= m.sum() <= 0.4 * n
    assert a.image0.shape == (64, 128) and a.gt_j.shape == (n,)
