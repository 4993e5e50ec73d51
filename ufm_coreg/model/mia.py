"""The MIA (multi-modal image assistant) transformer: shared attention + generic FFN + assistant FFNs.

One layer, for the tokens ``x`` of one image and ``s`` of the other (paper §3.1)::

    V'_l = MSCA(LN1(V_{l-1})) + V_{l-1}
    V_l  = MIA_FFN(LN2(V'_l)) + V'_l,      MIA_FFN(z) = G_l(z) + A_l(z)

How ``G_{l-1} + A_{l-1}`` of the paper is carried: a layer outputs ``V_l`` and the next layer's input
``G_{l-1} + A_{l-1}`` *is* ``V_{l-1}`` (generic and assistant outputs summed together with the
residual, as in a pre-LN transformer); reading the paper literally (dropping the ``V'_l`` residual
between layers) would cut the residual stream.

``MSCA(z)`` (module ``attn``, :class:`~ufm_coreg.model.attention.MSCA`) for image 0 is
``out_self(Attn(q0, k0, v0)) + out_cross(Attn(q0, k1, v1))``: self-attention inside the image plus
cross-attention to the other image, one set of q/k/v projections; image 1 symmetrically. The
attention, ``norm1``, ``norm2`` and ``ffn_generic`` are shared by all modalities; ``assistants[X]`` is
the same-modal (X-X) FFN, ``pair_assistants["a__b"]`` the cross-modal pair FFN (top M layers only).

Routing (which assistant runs), for an item with modalities (X, Y):
- X == Y: ``assistants[X]`` for both images in every layer;
- X != Y, layer < L - M: ``assistants[X]`` for image 0 tokens, ``assistants[Y]`` for image 1 tokens;
- X != Y, layer >= L - M: ``pair_assistants[pair_key(X, Y)]`` for the tokens of both images.

Assistant output layers (``fc2``) are zero-initialised: a fresh assistant adds nothing, so staged
training starts from the generic network and the assistant grows as a perturbation.
Parameter names (freeze groups): ``layers.<l>.attn.*``, ``layers.<l>.norm1.*`` (shared attention); ``layers.<l>.norm2.*`` and ``layers.<l>.ffn_generic.*``
(generic FFN); ``layers.<l>.assistants.<X>.*``; ``layers.<l>.pair_assistants.<a>__<b>.*``.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ..errors import ModalityError
from ..modalities import get_modality, pair_key
from .attention import MSCA

__all__ = ["FFN", "MIALayer", "MIATransformer", "module_key"]


def module_key(pair: str) -> str:
    """ModuleDict key of a canonical pair key: ``"optical-sar"`` -> ``"optical__sar"``."""
    return pair.replace("-", "__")


class FFN(nn.Module):
    """``fc2(GELU(fc1(x)))``; ``zero_out`` zero-initialises ``fc2`` (assistants)."""

    def __init__(self, dim: int, hidden: int, zero_out: bool = False) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)
        if zero_out:
            nn.init.zeros_(self.fc2.weight)
            nn.init.zeros_(self.fc2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


#: a route: list of (ModuleDict name, key, batch indices or None for "all items")
Route = list


class MIALayer(nn.Module):
    def __init__(
        self,
        dim: int,
        heads: int,
        ffn_dim: int,
        assistant_dim: int,
        attention: str,
        modalities: Sequence[str],
        pairs: Sequence[str],
        pair_layer: bool,
        use_generic_ffn: bool = True,
        use_assistant_ffn: bool = True,
    ) -> None:
        super().__init__()
        self.dim, self.assistant_dim = dim, assistant_dim
        self.pair_layer = pair_layer
        self.use_generic_ffn, self.use_assistant_ffn = use_generic_ffn, use_assistant_ffn
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MSCA(dim, heads, attention)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn_generic = FFN(dim, ffn_dim)
        self.assistants = nn.ModuleDict({m: FFN(dim, assistant_dim, zero_out=True) for m in modalities})
        self.pair_assistants = nn.ModuleDict(
            {module_key(p): FFN(dim, assistant_dim, zero_out=True) for p in pairs} if pair_layer else {}
        )

    # ------------------------------------------------------------------ parts
    def mia_ffn(self, z: torch.Tensor, route: Route) -> torch.Tensor:
        """Generic FFN output + assistant FFN output (each switchable); z [B, N, C]."""
        out = self.ffn_generic(z) if self.use_generic_ffn else None
        if self.use_assistant_ffn:
            if len(route) == 1 and route[0][2] is None:
                group, key, _ = route[0]
                a = getattr(self, group)[key](z)
            else:
                a = z.new_zeros(z.shape)
                for group, key, idx in route:
                    a = a.index_put((idx,), getattr(self, group)[key](z[idx]))
            out = a if out is None else out + a
        return out if out is not None else torch.zeros_like(z)

    def forward(self, x0, x1, route0: Route, route1: Route, mask0=None, mask1=None):
        a0, a1 = self.attn(self.norm1(x0), self.norm1(x1), mask0, mask1)
        v0 = a0 + x0
        v1 = a1 + x1
        return self.mia_ffn(self.norm2(v0), route0) + v0, self.mia_ffn(self.norm2(v1), route1) + v1

    # ------------------------------------------------------------------ growth (fine-tuning)
    def add_assistant(self, name: str, source: nn.Module | None) -> None:
        ffn = FFN(self.dim, self.assistant_dim, zero_out=True)
        if source is not None:
            ffn.load_state_dict(source.state_dict())
        self.assistants[name] = ffn.to(self.norm1.weight.device, self.norm1.weight.dtype)

    def add_pair_assistant(self, key: str, source: nn.Module | None) -> None:
        if not self.pair_layer:
            return
        ffn = FFN(self.dim, self.assistant_dim, zero_out=True)
        if source is not None:
            ffn.load_state_dict(source.state_dict())
        self.pair_assistants[module_key(key)] = ffn.to(self.norm1.weight.device, self.norm1.weight.dtype)


def _groups(keys: list) -> Route:
    """[(group, key)] per item -> route grouped by module, indices None when all items agree."""
    uniq = list(dict.fromkeys(keys))
    if len(uniq) == 1:
        return [(uniq[0][0], uniq[0][1], None)]
    route = []
    for u in uniq:
        idx = torch.tensor([i for i, k in enumerate(keys) if k == u], dtype=torch.long)
        route.append((u[0], u[1], idx))
    return route


class MIATransformer(nn.Module):
    """L MIA layers; the top ``n_pair_layers`` (M) carry the X-Y pair assistants."""

    def __init__(
        self,
        dim: int,
        heads: int,
        n_layers: int,
        n_pair_layers: int,
        ffn_dim: int,
        assistant_dim: int,
        attention: str,
        modalities: Sequence[str],
        pairs: Sequence[str],
        use_generic_ffn: bool = True,
        use_assistant_ffn: bool = True,
    ) -> None:
        super().__init__()
        self.modalities = list(modalities)
        self.pairs = list(pairs)
        self.pair_start = n_layers - n_pair_layers
        self.layers = nn.ModuleList(
            MIALayer(
                dim, heads, ffn_dim, assistant_dim, attention, modalities, pairs,
                pair_layer=l >= self.pair_start, use_generic_ffn=use_generic_ffn,
                use_assistant_ffn=use_assistant_ffn,
            )
            for l in range(n_layers)
        )

    def check_pair(self, m0: str, m1: str) -> tuple[str, str]:
        m0, m1 = get_modality(m0).name, get_modality(m1).name
        for m in (m0, m1):
            if m not in self.modalities:
                raise ModalityError(
                    f"this UFM model has no assistant for modality {m!r} (it knows {self.modalities}); "
                    f"add it with model.add_modality({m!r}) and fine-tune, or pick a known modality"
                )
        if m0 != m1 and pair_key(m0, m1) not in self.pairs:
            raise ModalityError(
                f"this UFM model has no pair assistant for {pair_key(m0, m1)!r} (pairs: {self.pairs}); "
                f"build the model with that pair in UFMConfig.pairs"
            )
        return m0, m1

    def routes(self, pairs: Sequence[tuple[str, str]], pair_layer: bool) -> tuple[Route, Route]:
        """Per-image routes for one layer kind, for items with modality pairs ``pairs``."""
        k0, k1 = [], []
        for m0, m1 in pairs:
            if m0 == m1:
                k0.append(("assistants", m0))
                k1.append(("assistants", m1))
            elif pair_layer:
                key = ("pair_assistants", module_key(pair_key(m0, m1)))
                k0.append(key)
                k1.append(key)
            else:
                k0.append(("assistants", m0))
                k1.append(("assistants", m1))
        return _groups(k0), _groups(k1)

    def forward(self, x0, x1, pairs: Sequence[tuple[str, str]], mask0=None, mask1=None):
        """x0 [B, N0, C], x1 [B, N1, C]; ``pairs``: one (modality0, modality1) per item (checked)."""
        uniq = {p: self.check_pair(*p) for p in dict.fromkeys(tuple(p) for p in pairs)}
        pairs = [uniq[tuple(p)] for p in pairs]
        low = self.routes(pairs, False)
        high = self.routes(pairs, True)
        for l, layer in enumerate(self.layers):
            r0, r1 = high if l >= self.pair_start else low
            x0, x1 = layer(x0, x1, r0, r1, mask0, mask1)
        return x0, x1

    def add_modality(self, name: str, new_pairs: Sequence[str], init_from: str | None) -> None:
        """Add ``assistants[name]`` in every layer and ``pair_assistants`` for ``new_pairs``.

        ``init_from`` None: zero output (the new modality runs the generic path unchanged); a
        modality name: copy that modality's assistants (and, for pair (name, Y), the pair (src, Y);
        for the pair (name, src), src's X-X assistant)."""
        for layer in self.layers:
            layer.add_assistant(name, None if init_from is None else layer.assistants[init_from])
            for p in new_pairs:
                src = None
                if init_from is not None and layer.pair_layer:
                    a, _, b = p.partition("-")
                    other = b if a == name else a
                    if other == init_from:
                        src = layer.assistants[init_from]
                    else:
                        k = module_key(pair_key(init_from, other))
                        src = layer.pair_assistants[k] if k in layer.pair_assistants else None
                layer.add_pair_assistant(p, src)
        self.modalities.append(name)
        self.pairs.extend(new_pairs)
