"""Structure input for the UFM backbone: channel features of oriented gradients (CFOG) in torch.

``UFMConfig.input_features = "structure"`` feeds the backbone, instead of the image's intensity, the
CFOG descriptor field of Ye, Bruzzone, Shan, Bovolo & Zhu ("Fast and robust matching for multimodal
remote sensing image registration", IEEE TGRS 57(11), 2019), the same definition as
:func:`ufm_coreg.matching.structural.cfog_features`: per image, standardised intensity, a Gaussian
pre-blur (``sigma``), Sobel gradients, the unsigned directional derivative for ``orientations``
angles in [0°, 180°), each smoothed in space (``cell_sigma``) and by [1, 2, 1] across neighbouring
orientations, then unit length per pixel (with a floor of 1 % of the mean length, so flat areas stay
near zero). Unsigned orientations are blind to contrast inversion and the per-pixel normalisation to
the sensors' different edge strengths, so the network starts from a representation in which SAR,
NIR, thermal and optical images of one scene already look alike; what it learns on optical pairs
then carries over to the other modalities.

Input [B, 1, H, W] (normalised image), output [B, orientations, H, W]; no parameters.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["StructureInput"]


def _gauss_kernel(sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(3.0 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


class StructureInput(nn.Module):
    """CFOG channels of a one-band image batch (see the module docstring)."""

    def __init__(self, orientations: int = 9, sigma: float = 0.5, cell_sigma: float = 0.8) -> None:
        super().__init__()
        if orientations < 2:
            raise ValueError(f"orientations must be >= 2, got {orientations}")
        self.orientations = int(orientations)
        self.register_buffer("k_pre", _gauss_kernel(sigma), persistent=False)
        self.register_buffer("k_cell", _gauss_kernel(cell_sigma), persistent=False)
        t = torch.arange(self.orientations, dtype=torch.float32) * math.pi / self.orientations
        self.register_buffer("cos_t", torch.cos(t).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("sin_t", torch.sin(t).view(1, -1, 1, 1), persistent=False)
        sob = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) * 0.125
        self.register_buffer("sobel", torch.stack([sob, sob.t()])[:, None], persistent=False)

    @staticmethod
    def _blur(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        c, r = x.shape[1], k.numel() // 2
        kx = k.to(x.dtype).view(1, 1, 1, -1).expand(c, 1, 1, -1)
        ky = k.to(x.dtype).view(1, 1, -1, 1).expand(c, 1, -1, 1)
        x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), kx, groups=c)
        return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), ky, groups=c)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        if img.dim() != 4 or img.shape[1] != 1:
            raise ValueError(f"StructureInput needs [B, 1, H, W], got {tuple(img.shape)}")
        x = img.float()
        mean = x.mean(dim=(2, 3), keepdim=True)
        sd = x.std(dim=(2, 3), keepdim=True).clamp_min(1e-6)
        x = self._blur((x - mean) / sd, self.k_pre)
        g = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), self.sobel.to(x.dtype))
        gx, gy = g[:, :1], g[:, 1:]
        feats = (self.cos_t * gx + self.sin_t * gy).abs()
        feats = self._blur(feats, self.k_cell)
        feats = (torch.roll(feats, 1, 1) + 2.0 * feats + torch.roll(feats, -1, 1)) * 0.25
        norm = torch.sqrt((feats * feats).sum(1, keepdim=True))
        floor = 0.01 * norm.mean(dim=(2, 3), keepdim=True) + 1e-6
        return (feats / (norm + floor)).to(img.dtype)
