"""Coarse stage: positional encoding, dual-softmax confidence and coarse match selection.

Token index of coarse cell (row r, column c) is ``r * w_c + c``; its centre in input pixels is
``(8c + 3.5, 8r + 3.5)`` (0-based pixel centres).
"""
from __future__ import annotations

import math

import torch

__all__ = [
    "sine_position_encoding",
    "dual_softmax",
    "mask_border",
    "border_keep",
    "coarse_matches_blockwise",
    "select_matches",
    "cell_centers",
]


def sine_position_encoding(dim: int, h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """LoFTR-style 2-D sine encoding [dim, h, w] (dim multiple of 4); position = cell index."""
    if dim % 4:
        raise ValueError(f"position encoding needs a channel count divisible by 4, got {dim}")
    y = torch.arange(h, device=device, dtype=torch.float32)[:, None].expand(h, w)
    x = torch.arange(w, device=device, dtype=torch.float32)[None, :].expand(h, w)
    div = torch.exp(torch.arange(0, dim // 2, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / (dim // 2)))
    div = div[:, None, None]
    pe = torch.zeros(dim, h, w, device=device)
    pe[0::4] = torch.sin(x[None] * div)
    pe[1::4] = torch.cos(x[None] * div)
    pe[2::4] = torch.sin(y[None] * div)
    pe[3::4] = torch.cos(y[None] * div)
    return pe.to(dtype)


def dual_softmax(sim: torch.Tensor, mask0=None, mask1=None) -> torch.Tensor:
    """Dual-softmax probabilities from a score matrix.

    sim [B, N0, N1] (already divided by the temperature); mask0 [B, N0], mask1 [B, N1] bool valid.
    Invalid rows/columns are removed *before* the softmax (they take no probability mass) and are 0
    in the result: ``P = softmax_rows(S) * softmax_cols(S)``. Computed in float32.
    """
    sim = sim.float()
    valid = None
    if mask0 is not None or mask1 is not None:
        b, n0, n1 = sim.shape
        m0 = torch.ones(b, n0, dtype=torch.bool, device=sim.device) if mask0 is None else mask0.bool()
        m1 = torch.ones(b, n1, dtype=torch.bool, device=sim.device) if mask1 is None else mask1.bool()
        valid = m0[:, :, None] & m1[:, None, :]
        sim = sim.masked_fill(~valid, -1e9)
    conf = torch.softmax(sim, 1) * torch.softmax(sim, 2)
    if valid is not None:
        conf = conf.masked_fill(~valid, 0.0)
    return conf


def border_keep(hw, border: int, mask=None, batch: int = 1, device=None) -> torch.Tensor:
    """[B, h*w] bool: valid cells not within ``border`` cells of the edge of the valid area.

    With a mask the border is that of the bounding box of the item's valid cells (so padding does not
    hide the real image edge); without one it is the grid edge."""
    h, w = hw
    if mask is not None:
        batch, device = mask.shape[0], mask.device
    keep = torch.zeros(batch, h, w, dtype=torch.bool, device=device)
    for k in range(batch):
        if mask is None:
            r0, r1, c0, c1 = 0, h - 1, 0, w - 1
        else:
            m = mask[k].view(h, w)
            rows = torch.nonzero(m.any(1)).flatten()
            cols = torch.nonzero(m.any(0)).flatten()
            if len(rows) == 0:
                continue
            r0, r1, c0, c1 = int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
        keep[k, r0 + border : r1 - border + 1, c0 + border : c1 - border + 1] = True
    keep = keep.view(batch, h * w)
    if mask is not None:
        keep &= mask.view(batch, h * w).bool()
    return keep


def mask_border(conf: torch.Tensor, hw0, hw1, border: int, mask0=None, mask1=None) -> torch.Tensor:
    """conf [B, N0, N1] with the cells of :func:`border_keep` (border and invalid) zeroed (a copy)."""
    if border <= 0:
        return conf
    b = conf.shape[0]
    k0 = border_keep(hw0, border, mask0, b, conf.device)
    k1 = border_keep(hw1, border, mask1, b, conf.device)
    return conf * k0[:, :, None] * k1[:, None, :]


def select_matches(conf: torch.Tensor, threshold: float, hw0, hw1, border: int = 0, mask0=None, mask1=None):
    """Threshold + border removal + mutual nearest neighbour -> (b_ids, i_ids, j_ids, mconf)."""
    conf_b = mask_border(conf, hw0, hw1, border, mask0, mask1)
    keep = conf_b > threshold
    keep &= conf_b == conf_b.max(dim=2, keepdim=True).values
    keep &= conf_b == conf_b.max(dim=1, keepdim=True).values
    b_ids, i_ids, j_ids = torch.nonzero(keep, as_tuple=True)
    return b_ids, i_ids, j_ids, conf[b_ids, i_ids, j_ids]


def cell_centers(ids: torch.Tensor, w_c: int, scale: int = 8) -> torch.Tensor:
    """Token indices -> cell centres in input pixels, [M, 2] (x, y) = (8c + 3.5, 8r + 3.5)."""
    r = torch.div(ids, w_c, rounding_mode="floor")
    c = ids - r * w_c
    half = (scale - 1) / 2.0
    return torch.stack([c * scale + half, r * scale + half], dim=1).float()


def coarse_matches_blockwise(feat0, feat1, scale: float, threshold: float, hw0, hw1, border: int = 0,
                             mask0=None, mask1=None, block: int = 128):
    """Inference-only equivalent of ``select_matches(dual_softmax(scale * f0 @ f1^T))`` without the
    N0×N1 matrix (memory O(block × N1)); identical confidences, mutual NN on ``log P``.

    ``log P(i, j) = 2 S(i, j) - lse_j S(i, ·) - lse_i S(·, j)``: pass 1 computes both log-sum-exps
    block by block (streaming over rows for the column one), pass 2 the row and column argmax of
    ``log P`` over the non-border valid cells. feat0 [B, N0, C], feat1 [B, N1, C]; masks [B, N] bool.
    Returns (b_ids, i_ids, j_ids, conf) like :func:`select_matches`.
    """
    bsz, n0, _ = feat0.shape
    n1 = feat1.shape[1]
    dev = feat0.device
    keep0 = border_keep(hw0, max(border, 0), mask0, bsz, dev)
    keep1 = border_keep(hw1, max(border, 0), mask1, bsz, dev)
    neg = -1e9
    out_b, out_i, out_j, out_c = [], [], [], []
    for b in range(bsz):
        f0, f1t = feat0[b].float(), feat1[b].float().t().contiguous()
        m0 = None if mask0 is None else mask0[b].bool()
        m1 = None if mask1 is None else mask1[b].bool()

        def scores(s, e):
            sc = (f0[s:e] @ f1t) * scale
            if m1 is not None:
                sc.masked_fill_(~m1[None, :], neg)
            if m0 is not None:
                sc.masked_fill_(~m0[s:e, None], neg)
            return sc

        lse_r = torch.empty(n0, device=dev)
        col_max = torch.full((n1,), -float("inf"), device=dev)
        col_sum = torch.zeros(n1, device=dev)
        for s in range(0, n0, block):
            e = min(s + block, n0)
            sc = scores(s, e)
            lse_r[s:e] = torch.logsumexp(sc, 1)
            new_max = torch.maximum(col_max, sc.max(0).values)
            col_sum = col_sum * torch.exp(col_max - new_max) + torch.exp(sc - new_max[None, :]).sum(0)
            col_max = new_max
        lse_c = col_max + torch.log(col_sum)
        row_best = torch.empty(n0, device=dev)
        row_arg = torch.empty(n0, dtype=torch.long, device=dev)
        col_best = torch.full((n1,), -float("inf"), device=dev)
        col_arg = torch.zeros(n1, dtype=torch.long, device=dev)
        k1 = keep1[b]
        for s in range(0, n0, block):
            e = min(s + block, n0)
            lp = scores(s, e).mul_(2.0).sub_(lse_r[s:e, None]).sub_(lse_c[None, :])
            lp.masked_fill_(~k1[None, :], -float("inf"))
            lp.masked_fill_(~keep0[b, s:e, None], -float("inf"))
            v, a = lp.max(1)
            row_best[s:e], row_arg[s:e] = v, a
            cv, ca = lp.max(0)
            upd = cv > col_best
            col_best = torch.where(upd, cv, col_best)
            col_arg = torch.where(upd, ca + s, col_arg)
        i = torch.arange(n0, device=dev)
        conf = torch.exp(row_best)
        ok = torch.isfinite(row_best) & (col_arg[row_arg] == i) & (conf > threshold)
        ii = i[ok]
        out_b.append(torch.full_like(ii, b))
        out_i.append(ii)
        out_j.append(row_arg[ok])
        out_c.append(conf[ok])
    return torch.cat(out_b), torch.cat(out_i), torch.cat(out_j), torch.cat(out_c)
