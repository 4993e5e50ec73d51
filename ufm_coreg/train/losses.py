"""Losses of §3.3: coarse BCE on the dual-softmax probabilities and the fine losses.

Which fine loss runs when:

- **exact geometry** (every pair our sources make: known affine/homography, same-grid rasters,
  landmarks, single images; ``TrainPair.H_01`` is set): :func:`fine_loss_exact` — the distance between
  the predicted position ĵ and the true position of the query point, weighted by 1/σ². This is the
  "stricter form" allowed by UFM-METHOD.md §3: with exact geometry the epipolar line degenerates to
  the point itself.
- **relative geometry only** (a fundamental matrix ``F_01``, no H; e.g. a user's stereo pairs):
  :func:`fine_loss_epipolar` — the paper's epipolar distance of ĵ to the line ``F·i`` plus
  λ · cycle consistency ``‖h_{2→1}(h_{1→2}(i)) − i‖``, weighted by 1/σ². The coarse loss cannot be
  computed without depth, so such pairs train the fine stage only (on the network's own coarse matches).

The 1/σ² weighting: ``weighting="detached"`` (default) uses ``w = (1/σ²) / mean(1/σ²)`` with the
weights detached from the graph (as LoFTR does), so the network cannot lower the loss by inflating
σ² and the weights need no extra term; ``weighting="nll"`` lets σ² learn through the Gaussian
negative log-likelihood ``0.5·(d²/σ² + log σ²)`` with σ² clamped to ``[sigma2_min, ∞)`` — the log term
is what stops σ² from blowing up. Total: ``α·Loss_c + β·Loss_f``.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..errors import ConfigError

__all__ = ["LossConfig", "coarse_loss", "fine_loss_exact", "fine_loss_epipolar", "point_line_distance",
           "sigma_weights", "gt_dense"]


@dataclass(frozen=True)
class LossConfig:
    alpha: float = 1.0  #: weight of the coarse loss
    beta: float = 1.0  #: weight of the fine loss
    #: "balanced": pos_weight·mean over positives + neg_weight·mean over negatives (LoFTR style);
    #: "mean": the paper's plain mean BCE over all valid entries
    coarse_balance: str = "balanced"
    pos_weight: float = 1.0
    neg_weight: float = 1.0
    focal_gamma: float = 0.0  #: 0 = plain BCE; > 0 = focal modulation (1 - p_t)^gamma
    weighting: str = "detached"  #: "detached" | "nll" | "none" (see module doc)
    sigma2_min: float = 0.05  #: px², clamp of σ² (for the weights and the NLL)
    lambda_cycle: float = 1.0  #: λ of the epipolar + cycle loss
    max_fine_per_pair: int = 256  #: GT matches refined per pair per step (random subset)

    def __post_init__(self):
        if self.coarse_balance not in ("balanced", "mean"):
            raise ConfigError("loss.coarse_balance must be 'balanced' or 'mean'")
        if self.weighting not in ("detached", "nll", "none"):
            raise ConfigError("loss.weighting must be 'detached', 'nll' or 'none'")

    @classmethod
    def from_dict(cls, d: dict | None) -> "LossConfig":
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown loss key(s) {sorted(unknown)}; known: {sorted(names)}")
        return cls(**d)


def gt_dense(gt_j: torch.Tensor, n1: int) -> torch.Tensor:
    """Dense bool [B, N0, N1] GT matrix from per-row indices [B, N0] (-1 = no match)."""
    B, N0 = gt_j.shape
    out = torch.zeros(B, N0, n1, dtype=torch.bool, device=gt_j.device)
    b, i = torch.nonzero(gt_j >= 0, as_tuple=True)
    out[b, i, gt_j[b, i]] = True
    return out


def coarse_loss(conf: torch.Tensor, gt_j: torch.Tensor, valid0: torch.Tensor | None = None,
                valid1: torch.Tensor | None = None, cfg: LossConfig = LossConfig()) -> tuple[torch.Tensor, dict]:
    """BCE between dual-softmax probabilities ``conf`` [B, N0, N1] and the GT matrix.

    ``gt_j`` [B, N0] int64: the matching column of each row, or -1. ``valid0`` [B, N0] / ``valid1``
    [B, N1] bool: cells with data; negatives are counted only between valid cells (the model sets
    masked cells' probabilities to 0, which would otherwise inflate the count). Returns (loss, stats).
    """
    B, N0, N1 = conf.shape
    gt = gt_dense(gt_j, N1)
    p = conf.clamp(1e-6, 1.0 - 1e-6)
    pos = gt
    neg = ~gt
    if valid0 is not None:
        neg = neg & valid0[:, :, None]
    if valid1 is not None:
        neg = neg & valid1[:, None, :]
    lp = -torch.log(p)
    ln = -torch.log1p(-p)
    if cfg.focal_gamma > 0:
        lp = lp * (1.0 - p) ** cfg.focal_gamma
        ln = ln * p ** cfg.focal_gamma
    n_pos, n_neg = int(pos.sum()), int(neg.sum())
    zero = conf.sum() * 0.0
    if cfg.coarse_balance == "mean":
        n = n_pos + n_neg
        loss = (lp[pos].sum() + ln[neg].sum()) / max(n, 1) if n else zero
    else:
        loss_pos = lp[pos].mean() if n_pos else zero
        loss_neg = ln[neg].mean() if n_neg else zero
        loss = cfg.pos_weight * loss_pos + cfg.neg_weight * loss_neg
    stats = {"n_pos": n_pos, "n_neg": n_neg,
             "p_pos": float(p[pos].detach().mean()) if n_pos else 0.0}
    return loss, stats


def sigma_weights(sigma2: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Per-point weights ∝ 1/σ², normalised to mean 1 and detached ("detached"), or ones."""
    if cfg.weighting != "detached":
        return torch.ones_like(sigma2)
    inv = 1.0 / sigma2.detach().clamp_min(cfg.sigma2_min)
    return inv / inv.mean().clamp_min(1e-12)


def fine_loss_exact(kpts1: torch.Tensor, target1: torch.Tensor, sigma2: torch.Tensor,
                    cfg: LossConfig = LossConfig()) -> torch.Tensor:
    """Fine loss with exact geometry: ``mean_m w_m · ‖ĵ_m − j*_m‖`` (px) for ``weighting`` detached/none,
    or the Gaussian NLL ``mean_m 0.5·(‖ĵ_m − j*_m‖² / σ²_m + log σ²_m)`` for ``weighting="nll"``.

    ``kpts1``, ``target1``: [M, 2] image1 pixels; ``sigma2``: [M] px².
    """
    if kpts1.numel() == 0:
        return kpts1.sum() * 0.0
    d2 = ((kpts1 - target1) ** 2).sum(dim=-1)
    if cfg.weighting == "nll":
        s2 = sigma2.clamp_min(cfg.sigma2_min)
        return (0.5 * (d2 / s2 + torch.log(s2))).mean()
    d = torch.sqrt(d2 + 1e-12)
    return (sigma_weights(sigma2, cfg) * d).mean()


def point_line_distance(pts: torch.Tensor, lines: torch.Tensor) -> torch.Tensor:
    """Distance of points [M, 2] to lines [M, 3] (a·x + b·y + c = 0), in pixels."""
    num = (lines[:, 0] * pts[:, 0] + lines[:, 1] * pts[:, 1] + lines[:, 2]).abs()
    return num / torch.sqrt(lines[:, 0] ** 2 + lines[:, 1] ** 2).clamp_min(1e-12)


def fine_loss_epipolar(kpts0: torch.Tensor, kpts1: torch.Tensor, F: torch.Tensor, sigma2: torch.Tensor,
                       back0: torch.Tensor | None = None, cfg: LossConfig = LossConfig()) -> torch.Tensor:
    """The paper's fine loss for pairs with relative geometry only:
    ``mean_m w_m · [dist(ĵ_m, F·i_m) + λ·‖h_{2→1}(ĵ_m) − i_m‖]``, ``w_m`` ∝ 1/σ²(i_m) (detached).

    ``kpts0`` [M, 2] query points i in image0; ``kpts1`` [M, 2] predicted ĵ = h_{1→2}(i) in image1;
    ``F`` [M, 3, 3] (or [3, 3]) with x1ᵀ F x0 = 0; ``back0`` [M, 2] h_{2→1}(ĵ) mapped back into image0
    (None: no cycle term). With ``weighting="nll"`` the NLL form is used on the summed distance.
    """
    if kpts0.numel() == 0:
        return kpts1.sum() * 0.0
    ones = torch.ones_like(kpts0[:, :1])
    x0 = torch.cat([kpts0, ones], dim=1)
    Fm = F if F.dim() == 3 else F.expand(len(kpts0), 3, 3)
    lines = torch.einsum("mij,mj->mi", Fm.to(x0.dtype), x0)
    l_ep = point_line_distance(kpts1, lines)
    l_cy = torch.zeros_like(l_ep) if back0 is None else torch.sqrt(((back0 - kpts0) ** 2).sum(-1) + 1e-12)
    total = l_ep + cfg.lambda_cycle * l_cy
    if cfg.weighting == "nll":
        s2 = sigma2.clamp_min(cfg.sigma2_min)
        return (0.5 * (total ** 2 / s2 + torch.log(s2))).mean()
    return (sigma_weights(sigma2, cfg) * total).mean()
