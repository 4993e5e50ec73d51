"""Fine stage helpers: window gathering on the 1/2 features and the softmax expectation.

Geometry (input pixels are 0-based pixel centres; fine pixel u has input centre ``2u + 0.5``):
coarse cell (r, c) has its centre at input ``(8c + 3.5, 8r + 3.5)`` = fine ``(4c + 1.5, 4r + 1.5)``.
A window of even size W covers fine pixels ``4c + 2 - W/2 + k`` (k = 0..W-1), so it is centred
exactly on the cell centre; the offset of window position k from the centre is ``k - (W-1)/2`` fine
pixels = ``2k - (W-1)`` input pixels. (An odd window, e.g. 5×5, cannot be centred on the centre of a
cell of 4×4 fine pixels; hence the even default 6×6 = ±5 input pixels around the cell centre.)
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["gather_windows", "window_offsets", "expectation"]


def window_offsets(w: int, device=None) -> torch.Tensor:
    """[W*W, 2] (dx, dy) offsets of the window positions from the centre, in fine pixels (row-major)."""
    g = torch.arange(w, device=device, dtype=torch.float32) - (w - 1) / 2.0
    gy, gx = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)


def gather_windows(feat: torch.Tensor, b_ids, ids, w_c: int, window: int, cell_mask=None):
    """Windows of fine features around coarse cells.

    feat [B, C, Hf, Wf] (Hf = 4 h_c, Wf = 4 w_c); b_ids, ids [M] (batch item, coarse token index);
    cell_mask [B, h_c*w_c] bool valid coarse cells or None.
    Returns tokens [M, W*W, C] (row-major window positions) and valid [M, W*W] bool (inside the image
    and on a valid coarse cell); positions outside the image carry zero features.
    """
    _, c, hf, wf = feat.shape
    half = window // 2
    pad = max(half - 2, 0)
    fp = F.pad(feat, (pad, pad, pad, pad)).permute(0, 2, 3, 1)  # [B, Hf+2p, Wf+2p, C]
    r = torch.div(ids, w_c, rounding_mode="floor")
    cc = ids - r * w_c
    k = torch.arange(window, device=feat.device)
    rows = (4 * r + 2 - half)[:, None] + k[None, :]  # [M, W] fine rows (unpadded)
    cols = (4 * cc + 2 - half)[:, None] + k[None, :]
    tokens = fp[b_ids[:, None, None], (rows + pad)[:, :, None], (cols + pad)[:, None, :]]  # [M, W, W, C]
    inside = ((rows >= 0) & (rows < hf))[:, :, None] & ((cols >= 0) & (cols < wf))[:, None, :]
    if cell_mask is not None:
        cr = torch.div(rows.clamp(0, hf - 1), 4, rounding_mode="floor")
        ccol = torch.div(cols.clamp(0, wf - 1), 4, rounding_mode="floor")
        cell = cr[:, :, None] * w_c + ccol[:, None, :]
        inside = inside & torch.gather(cell_mask[b_ids], 1, cell.reshape(len(ids), -1)).view_as(inside)
    return tokens.reshape(len(ids), window * window, c), inside.reshape(len(ids), window * window)


def expectation(logits: torch.Tensor, window: int, valid=None):
    """Softmax expectation and total variance over a window.

    logits [M, W*W] (row-major); valid [M, W*W] bool or None (invalid positions get no mass).
    Returns (mean [M, 2] (dx, dy) in fine pixels from the window centre, var [M] = var_x + var_y in
    fine pixels², heatmap [M, W, W]).
    """
    logits = logits.float()
    if valid is not None:
        logits = logits.masked_fill(~valid, -1e9)
    prob = torch.softmax(logits, dim=1)
    g = window_offsets(window, logits.device)
    mean = prob @ g
    var = (prob @ (g**2)) - mean**2
    return mean, var.sum(dim=1).clamp_min(1e-10), prob.view(-1, window, window)
