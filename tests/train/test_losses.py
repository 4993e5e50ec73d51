"""Losses with hand-computed values."""
from __future__ import annotations

import math

import pytest
import torch

from ufm_coreg.errors import ConfigError
from ufm_coreg.train.losses import (LossConfig, coarse_loss, fine_loss_epipolar, fine_loss_exact, gt_dense,
                                    point_line_distance, sigma_weights)


def test_gt_dense():
    gt = torch.tensor([[1, -1, 0]])
    M = gt_dense(gt, 2)
    assert M.tolist() == [[[False, True], [False, False], [True, False]]]


def test_coarse_bce_balanced_and_mean():
    conf = torch.tensor([[[0.8, 0.1], [0.2, 0.5]]])
    gt_j = torch.tensor([[0, -1]])  # one positive at (0, 0)
    lp = -math.log(0.8)
    ln = [-math.log(0.9), -math.log(0.8), -math.log(0.5)]
    loss, st = coarse_loss(conf, gt_j, cfg=LossConfig())
    assert st["n_pos"] == 1 and st["n_neg"] == 3
    assert float(loss) == pytest.approx(lp + sum(ln) / 3, rel=1e-6)
    loss, _ = coarse_loss(conf, gt_j, cfg=LossConfig(coarse_balance="mean"))
    assert float(loss) == pytest.approx((lp + sum(ln)) / 4, rel=1e-6)
    loss, _ = coarse_loss(conf, gt_j, cfg=LossConfig(pos_weight=2.0, neg_weight=0.5))
    assert float(loss) == pytest.approx(2 * lp + 0.5 * sum(ln) / 3, rel=1e-6)


def test_coarse_negatives_only_between_valid_cells():
    conf = torch.tensor([[[0.8, 0.1], [0.2, 0.5]]])
    gt_j = torch.tensor([[0, -1]])
    valid0 = torch.tensor([[True, False]])
    loss, st = coarse_loss(conf, gt_j, valid0, None, LossConfig())
    assert st["n_neg"] == 1
    assert float(loss) == pytest.approx(-math.log(0.8) - math.log(0.9), rel=1e-6)


def test_coarse_focal():
    conf = torch.tensor([[[0.8, 0.1]]])
    gt_j = torch.tensor([[0]])
    loss, _ = coarse_loss(conf, gt_j, cfg=LossConfig(focal_gamma=2.0))
    assert float(loss) == pytest.approx(-(0.2 ** 2) * math.log(0.8) - (0.1 ** 2) * math.log(0.9), rel=1e-6)


def test_fine_exact_detached_weights():
    k1 = torch.tensor([[3.0, 4.0], [1.0, 0.0]], requires_grad=True)
    t1 = torch.zeros(2, 2)
    s2 = torch.tensor([1.0, 4.0], requires_grad=True)
    # weights 1/σ² = (1, 0.25), normalised to mean 1: (1.6, 0.4); distances (5, 1)
    loss = fine_loss_exact(k1, t1, s2, LossConfig())
    assert float(loss) == pytest.approx((1.6 * 5 + 0.4 * 1) / 2, rel=1e-5)
    loss.backward()
    assert s2.grad is None or float(s2.grad.abs().sum()) == 0.0  # detached: σ² gets no gradient
    assert torch.allclose(k1.grad[0], torch.tensor([1.6 * 0.6, 1.6 * 0.8]) / 2, atol=1e-5)


def test_fine_exact_nll_and_clamp():
    k1 = torch.tensor([[3.0, 4.0]])
    t1 = torch.zeros(1, 2)
    s2 = torch.tensor([2.0])
    loss = fine_loss_exact(k1, t1, s2, LossConfig(weighting="nll"))
    assert float(loss) == pytest.approx(0.5 * (25 / 2 + math.log(2)), rel=1e-6)
    s2 = torch.tensor([1e-4])
    loss = fine_loss_exact(k1, t1, s2, LossConfig(weighting="nll", sigma2_min=0.5))
    assert float(loss) == pytest.approx(0.5 * (25 / 0.5 + math.log(0.5)), rel=1e-6)
    w = sigma_weights(torch.tensor([1e-9, 1.0]), LossConfig(sigma2_min=0.5))
    assert torch.allclose(w, torch.tensor([2.0, 1.0]) / 1.5)


def test_fine_empty():
    z = torch.zeros(0, 2)
    assert float(fine_loss_exact(z, z, torch.zeros(0))) == 0.0


def test_point_line_and_epipolar_cycle():
    # line y = 2 (0·x + 1·y − 2 = 0); the point (5, 5) is 3 px away
    d = point_line_distance(torch.tensor([[5.0, 5.0]]), torch.tensor([[0.0, 1.0, -2.0]]))
    assert float(d) == pytest.approx(3.0)
    # a pure horizontal translation by 10 px: F = [t]_x for t = (10, 0, 1)... use the rectified-stereo F
    # whose epipolar lines are the rows: x1ᵀ F x0 = y1 − y0 = 0
    F = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    k0 = torch.tensor([[4.0, 7.0], [2.0, 1.0]])
    k1 = torch.tensor([[14.0, 9.0], [12.0, 1.0]])  # epipolar distances 2 and 0
    back = torch.tensor([[4.0, 10.0], [2.0, 1.0]])  # cycle errors 3 and 0
    s2 = torch.ones(2)
    loss = fine_loss_epipolar(k0, k1, F, s2, back, LossConfig(lambda_cycle=0.5))
    assert float(loss) == pytest.approx(((2 + 0.5 * 3) + 0) / 2, rel=1e-5)
    loss = fine_loss_epipolar(k0, k1, F, s2, None, LossConfig())
    assert float(loss) == pytest.approx(1.0, rel=1e-5)


def test_loss_config_rejects_unknown():
    with pytest.raises(ConfigError, match="unknown loss key"):
        LossConfig.from_dict({"alpah": 1})
    with pytest.raises(ConfigError):
        LossConfig(weighting="bogus")
