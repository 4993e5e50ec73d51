"""Multi-head attention used by the MIA transformer (shared by all modalities).

Two kernels, picked by ``UFMConfig.attention``:

- ``linear``: LoFTR-style linear attention with the feature map ``elu(x) + 1``; O(N·d²) so it scales
  to the 4096 tokens of a 512×512 image on a CPU.
- ``sdpa``: softmax attention through ``torch.nn.functional.scaled_dot_product_attention``; O(N²·d).

Masks are boolean ``[B, S]`` "valid" flags over the *source* (key/value) tokens; invalid keys never
contribute. Shapes: query ``x`` [B, L, C], source ``s`` [B, S, C] -> [B, L, C].
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["MSCA", "MultiHeadAttention", "linear_attention", "softmax_attention"]


def _fp32_if_half(*ts):
    """float16 sums over thousands of tokens can overflow: linear attention runs those in float32."""
    return tuple(t.float() if t.dtype == torch.float16 else t for t in ts)


def linear_attention(q, k, v, kv_mask=None, eps: float = 1e-6):
    """q [B, L, H, D], k/v [B, S, H, D], kv_mask [B, S] bool -> [B, L, H, D]."""
    dtype = q.dtype
    q, k, v = _fp32_if_half(q, k, v)
    if dtype != q.dtype:
        return linear_attention(q, k, v, kv_mask, eps).to(dtype)
    q = F.elu(q) + 1.0
    k = F.elu(k) + 1.0
    if kv_mask is not None:
        m = kv_mask[:, :, None, None].to(k.dtype)
        k = k * m
        v = v * m
    s = v.shape[1]
    v = v / s  # keeps the KV sum in a moderate range (fp16-safe), undone below
    kv = torch.einsum("bshd,bshv->bhdv", k, v)
    z = 1.0 / (torch.einsum("blhd,bhd->blh", q, k.sum(dim=1)) + eps)
    return torch.einsum("blhd,bhdv,blh->blhv", q, kv, z) * s


def softmax_attention(q, k, v, kv_mask=None):
    """q [B, L, H, D], k/v [B, S, H, D], kv_mask [B, S] bool -> [B, L, H, D]."""
    attn_mask = None
    if kv_mask is not None:
        # a batch item without any valid key would give NaN: let it attend everywhere instead
        # (its outputs are masked downstream anyway)
        kv_mask = kv_mask | ~kv_mask.any(dim=1, keepdim=True)
        attn_mask = kv_mask[:, None, None, :]
    out = F.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=attn_mask
    )
    return out.transpose(1, 2)


class MultiHeadAttention(nn.Module):
    """Projections ``q``, ``k``, ``v``, ``out`` around one of the two kernels (generic helper)."""

    def __init__(self, dim: int, heads: int, kind: str = "linear") -> None:
        super().__init__()
        if kind not in ("linear", "sdpa"):
            raise ValueError(f"attention kind must be 'linear' or 'sdpa', got {kind!r}")
        self.dim, self.heads, self.kind = dim, heads, kind
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False)

    def forward(self, x: torch.Tensor, source: torch.Tensor, source_mask: torch.Tensor | None = None):
        b, n, c = x.shape
        h, d = self.heads, c // self.heads
        q = self.q(x).view(b, n, h, d)
        k = self.k(source).view(b, source.shape[1], h, d)
        v = self.v(source).view(b, source.shape[1], h, d)
        if self.kind == "linear":
            msg = linear_attention(q, k, v, source_mask)
        else:
            msg = softmax_attention(q, k, v, source_mask)
        return self.out(msg.reshape(b, n, c))


class MSCA(nn.Module):
    """Multi-head self + cross attention of two token sets, shared by all modalities (paper's MSCA).

    One set of ``q``/``k``/``v`` projections per layer; for image 0 the message is
    ``out_self(Attn(q0, k0, v0)) + out_cross(Attn(q0, k1, v1))`` and symmetrically for image 1.
    Sharing the projections lets the cross-attention reuse the keys/values of the self-attention of
    the other image (with linear attention the cross term then costs only the read-out).
    z0 [B, N0, C], z1 [B, N1, C], masks [B, N] bool valid -> (a0 [B, N0, C], a1 [B, N1, C]).
    """

    def __init__(self, dim: int, heads: int, kind: str = "linear") -> None:
        super().__init__()
        if kind not in ("linear", "sdpa"):
            raise ValueError(f"attention kind must be 'linear' or 'sdpa', got {kind!r}")
        self.dim, self.heads, self.kind = dim, heads, kind
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.out_self = nn.Linear(dim, dim, bias=False)
        self.out_cross = nn.Linear(dim, dim, bias=False)

    def _qkv(self, z):
        b, n, c = z.shape
        h = self.heads
        return (self.q(z).view(b, n, h, c // h), self.k(z).view(b, n, h, c // h), self.v(z).view(b, n, h, c // h))

    def forward(self, z0, z1, mask0=None, mask1=None):
        b, n0, c = z0.shape
        n1 = z1.shape[1]
        same = n0 == n1 and (mask0 is None) == (mask1 is None)
        if same:  # both images in one batch of 2B items
            q, k, v = self._qkv(torch.cat([z0, z1], 0))
            m = None if mask0 is None else torch.cat([mask0, mask1], 0)
            if self.kind == "linear":
                q, k, v = _fp32_if_half(q, k, v)
                kv, ksum = _linear_kv(k, v, m)
                qf = F.elu(q) + 1.0
                swap = lambda t: torch.cat([t[b:], t[:b]], 0)  # noqa: E731
                s_msg = _linear_read(qf, kv, ksum, n0)
                c_msg = _linear_read(qf, swap(kv), swap(ksum), n0)
            else:
                swap = lambda t: torch.cat([t[b:], t[:b]], 0)  # noqa: E731
                s_msg = softmax_attention(q, k, v, m)
                c_msg = softmax_attention(q, swap(k), swap(v), None if m is None else swap(m))
            s_msg, c_msg = s_msg.to(z0.dtype), c_msg.to(z0.dtype)
            out = self.out_self(s_msg.reshape(2 * b, n0, c)) + self.out_cross(c_msg.reshape(2 * b, n0, c))
            return out[:b], out[b:]
        q0, k0, v0 = self._qkv(z0)
        q1, k1, v1 = self._qkv(z1)
        att = linear_attention if self.kind == "linear" else softmax_attention
        a0 = self.out_self(att(q0, k0, v0, mask0).reshape(b, n0, c)) + self.out_cross(
            att(q0, k1, v1, mask1).reshape(b, n0, c))
        a1 = self.out_self(att(q1, k1, v1, mask1).reshape(b, n1, c)) + self.out_cross(
            att(q1, k0, v0, mask0).reshape(b, n1, c))
        return a0, a1


def _linear_kv(k, v, kv_mask=None):
    """Key/value summaries of linear attention: kv [B, H, D, D] (already / S), ksum [B, H, D]."""
    k = F.elu(k) + 1.0
    if kv_mask is not None:
        m = kv_mask[:, :, None, None].to(k.dtype)
        k = k * m
        v = v * m
    s = v.shape[1]
    return torch.einsum("bshd,bshv->bhdv", k, v / s), k.sum(dim=1)


def _linear_read(qf, kv, ksum, s: int, eps: float = 1e-6):
    """Read-out of linear attention for feature-mapped queries qf [B, L, H, D] -> [B, L, H, D]."""
    z = 1.0 / (torch.einsum("blhd,bhd->blh", qf, ksum) + eps)
    return torch.einsum("blhd,bhdv->blhv", qf, kv) * (z * s)[..., None]
