"""The UFM network: numbered stages over backbone, coarse MIA transformer, coarse and fine matching.

Forward contract (all tensors on the model's device):

``extract(img0, img1, modalities, mask0=None, mask1=None) -> feats``
    img0/img1 float [B, 1, H, W] in [0, 1] (already normalised), H and W multiples of 8 (the two
    images may differ in size); mask0/mask1 bool [B, H/8, W/8] valid coarse cells or None;
    modalities: one pair ``(m0, m1)`` for the whole batch or a list of B pairs.
    feats: ``feat_c0`` [B, N0, C], ``feat_c1`` [B, N1, C] (after the coarse MIA transformer),
    ``feat_f0``/``feat_f1`` [B, Cf, H/2, W/2] (fine backbone features), ``hw0_c``, ``hw1_c``,
    ``hw0_f``, ``hw1_f`` (h, w) tuples, ``mask0``/``mask1`` [B, N] or None, ``pairs`` (B pairs).
``coarse_confidence(feats) -> conf`` [B, N0, N1] dual-softmax probabilities (masked cells 0).
``fine_predict(feats, b_ids, i_ids, j_ids) -> dict``
    ``kpts0`` [M, 2] centre of coarse cell i in image0 input pixels (8c + 3.5, 8r + 3.5);
    ``kpts1`` [M, 2] softmax expectation in the fine window around cell j, image1 input pixels;
    ``sigma2`` [M] total variance (var_x + var_y) of that softmax, image1 input pixels²;
    ``heatmap`` [M, W, W] the softmax itself. All differentiable.
``match(img0, img1, modalities, mask0=None, mask1=None, threshold=None, max_matches=None) -> dict`` (no grad)
    ``kpts0``, ``kpts1`` [M, 2], ``conf`` [M], ``sigma2`` [M], ``b_ids`` [M] (plus ``i_ids``, ``j_ids``).

Pixel convention: x = column, y = row, 0-based pixel centres, in the (padded) network input.
"""
from __future__ import annotations

import logging
import math

import torch
from torch import nn

from ..errors import ModalityError
from ..modalities import get_modality, pair_key
from .backbone import Backbone
from .coarse import cell_centers, coarse_matches_blockwise, dual_softmax, sine_position_encoding
from .config import UFMConfig
from .fine import expectation, gather_windows
from .mia import MIATransformer
from .structure import StructureInput

__all__ = ["UFM", "normalise_pairs", "top_per_item"]

log = logging.getLogger(__name__)


def normalise_pairs(modalities, batch: int) -> list[tuple[str, str]]:
    """One (m0, m1) pair for the batch, or B pairs -> list of B canonical-name pairs."""
    if (
        isinstance(modalities, (tuple, list))
        and len(modalities) == 2
        and all(isinstance(m, str) for m in modalities)
    ):
        pair = (get_modality(modalities[0]).name, get_modality(modalities[1]).name)
        return [pair] * batch
    pairs = [(get_modality(a).name, get_modality(b).name) for a, b in modalities]
    if len(pairs) != batch:
        raise ValueError(f"got {len(pairs)} modality pairs for a batch of {batch}")
    return pairs


def top_per_item(b_ids: torch.Tensor, conf: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (ascending) of the ``k`` most confident entries of every batch item (stable ties)."""
    if len(b_ids) == 0 or k <= 0:
        return torch.zeros(0, dtype=torch.long, device=b_ids.device)
    keep = []
    for b in torch.unique(b_ids).tolist():
        idx = torch.nonzero(b_ids == b).flatten()
        if len(idx) > k:
            order = torch.sort(conf[idx], descending=True, stable=True).indices[:k]
            idx = idx[order]
        keep.append(idx)
    return torch.sort(torch.cat(keep)).values


class UFM(nn.Module):
    """UFM matcher network (see module docstring for the contract)."""

    def __init__(self, cfg: UFMConfig | None = None) -> None:
        super().__init__()
        cfg = cfg if cfg is not None else UFMConfig.preset("tiny")
        self.cfg = cfg
        self.structure = StructureInput(cfg.structure_orientations) if cfg.input_features == "structure" else None
        self.backbone = Backbone(cfg.backbone_dims, cfg.fpn_dim, cfg.d_model, cfg.fine_dim, cfg.blocks_coarse,
                                 cfg.input_channels)
        self.coarse_mia = MIATransformer(
            cfg.d_model, cfg.n_heads, cfg.n_layers, cfg.n_pair_layers, cfg.ffn_dim, cfg.assistant_dim,
            cfg.attention, cfg.modalities, cfg.pairs, cfg.use_generic_ffn, cfg.use_assistant_ffn,
        )
        w2 = cfg.fine_window**2
        self.fine_merge = nn.Linear(cfg.d_model, cfg.fine_dim)
        self.fine_pos = nn.Parameter(torch.randn(w2, cfg.fine_dim) * 0.02)
        self.fine_mia = MIATransformer(
            cfg.fine_dim, cfg.fine_heads, cfg.fine_layers, cfg.fine_pair_layers, cfg.fine_ffn_dim,
            cfg.fine_assistant_dim, cfg.fine_attention, cfg.modalities, cfg.pairs,
            cfg.use_generic_ffn, cfg.use_assistant_ffn,
        )
        self._pe_cache: dict = {}

    # ------------------------------------------------------------------ info
    @property
    def modalities(self) -> list[str]:
        return list(self.cfg.modalities)

    @property
    def pairs(self) -> list[str]:
        return list(self.cfg.pairs)

    def _pe(self, h: int, w: int, ref: torch.Tensor) -> torch.Tensor:
        key = (h, w, ref.device, ref.dtype)
        pe = self._pe_cache.get(key)
        if pe is None:
            if len(self._pe_cache) > 16:
                self._pe_cache.clear()
            pe = sine_position_encoding(self.cfg.d_model, h, w, ref.device, ref.dtype)
            self._pe_cache[key] = pe
        return pe

    # ------------------------------------------------------------------ 1. features + coarse MIA
    def extract(self, img0, img1, modalities=("optical", "optical"), mask0=None, mask1=None) -> dict:
        b = img0.shape[0]
        for img, name in ((img0, "img0"), (img1, "img1")):
            if img.dim() != 4 or img.shape[1] != 1 or img.shape[2] % 8 or img.shape[3] % 8:
                raise ValueError(f"{name} must be [B, 1, H, W] with H, W multiples of 8, got {tuple(img.shape)}")
        pairs = normalise_pairs(modalities, b)
        # 1. backbone (both images in one call when their sizes agree), on the structure channels
        #    when cfg.input_features == "structure"
        if self.structure is not None:
            img0, img1 = self.structure(img0), self.structure(img1)
        if img0.shape == img1.shape:
            c, f = self.backbone(torch.cat([img0, img1], 0))
            c0, c1, f0, f1 = c[:b], c[b:], f[:b], f[b:]
        else:
            c0, f0 = self.backbone(img0)
            c1, f1 = self.backbone(img1)
        hw0_c, hw1_c = tuple(c0.shape[2:]), tuple(c1.shape[2:])
        # 2. positional encoding, tokens
        t0 = (c0 + self._pe(*hw0_c, c0)).flatten(2).transpose(1, 2)
        t1 = (c1 + self._pe(*hw1_c, c1)).flatten(2).transpose(1, 2)
        m0 = None if mask0 is None else mask0.reshape(b, -1).bool()
        m1 = None if mask1 is None else mask1.reshape(b, -1).bool()
        for m, n, name in ((m0, t0.shape[1], "mask0"), (m1, t1.shape[1], "mask1")):
            if m is not None and m.shape[1] != n:
                raise ValueError(f"{name} must be [B, H/8, W/8] ({n} cells), got {m.shape[1]} cells")
        # 3. coarse MIA transformer
        feat_c0, feat_c1 = self.coarse_mia(t0, t1, pairs, m0, m1)
        return {
            "feat_c0": feat_c0, "feat_c1": feat_c1, "feat_f0": f0, "feat_f1": f1,
            "hw0_c": hw0_c, "hw1_c": hw1_c, "hw0_f": tuple(f0.shape[2:]), "hw1_f": tuple(f1.shape[2:]),
            "mask0": m0, "mask1": m1, "pairs": pairs,
        }

    # ------------------------------------------------------------------ 2. coarse matching
    def coarse_confidence(self, feats: dict) -> torch.Tensor:
        c = feats["feat_c0"].shape[-1]
        sim = torch.einsum("bnc,bmc->bnm", feats["feat_c0"], feats["feat_c1"]) / (c * self.cfg.coarse_temperature)
        return dual_softmax(sim, feats["mask0"], feats["mask1"])

    # ------------------------------------------------------------------ 3. fine matching
    def fine_predict(self, feats: dict, b_ids, i_ids, j_ids) -> dict:
        cfg = self.cfg
        win = cfg.fine_window
        w0c, w1c = feats["hw0_c"][1], feats["hw1_c"][1]
        m = len(b_ids)
        centers0 = cell_centers(i_ids, w0c).to(feats["feat_f0"].dtype)
        centers1 = cell_centers(j_ids, w1c).to(feats["feat_f1"].dtype)
        if m == 0:
            z = feats["feat_f0"].new_zeros((0, 2))
            return {"kpts0": z, "kpts1": z.clone(), "sigma2": z.new_zeros(0),
                    "heatmap": z.new_zeros((0, win, win))}
        tok0, val0 = gather_windows(feats["feat_f0"], b_ids, i_ids, w0c, win, feats["mask0"])
        tok1, val1 = gather_windows(feats["feat_f1"], b_ids, j_ids, w1c, win, feats["mask1"])
        tok0 = tok0 + self.fine_merge(feats["feat_c0"][b_ids, i_ids])[:, None, :] + self.fine_pos
        tok1 = tok1 + self.fine_merge(feats["feat_c1"][b_ids, j_ids])[:, None, :] + self.fine_pos
        pairs = feats["pairs"]
        match_pairs = [pairs[k] for k in b_ids.tolist()] if len(set(pairs)) > 1 else [pairs[0]] * m
        tok0, tok1 = self.fine_mia(tok0, tok1, match_pairs, val0, val1)
        h = win // 2
        centre = tok0.view(m, win, win, -1)[:, h - 1 : h + 1, h - 1 : h + 1].mean(dim=(1, 2))  # [M, Cf]
        logits = torch.einsum("mc,mkc->mk", centre, tok1) / math.sqrt(tok1.shape[-1])
        mean, var, heat = expectation(logits, win, val1)
        return {
            "kpts0": centers0,
            "kpts1": centers1 + 2.0 * mean.to(centers1.dtype),
            "sigma2": 4.0 * var,
            "heatmap": heat,
        }

    # ------------------------------------------------------------------ 4. inference
    @torch.no_grad()
    def match(self, img0, img1, modalities=("optical", "optical"), mask0=None, mask1=None,
              threshold: float | None = None, max_matches: int | None = None) -> dict:
        """Inference; ``threshold`` overrides ``cfg.match_threshold``; ``max_matches`` keeps, per
        batch item, the most confident coarse matches before fine refinement (None = all)."""
        feats = self.extract(img0, img1, modalities, mask0, mask1)
        thr = self.cfg.match_threshold if threshold is None else threshold
        c = feats["feat_c0"].shape[-1]
        # same result as select_matches(coarse_confidence(feats), ...) without the N0 x N1 matrix
        b_ids, i_ids, j_ids, mconf = coarse_matches_blockwise(
            feats["feat_c0"], feats["feat_c1"], 1.0 / (c * self.cfg.coarse_temperature), thr,
            feats["hw0_c"], feats["hw1_c"], self.cfg.border_rm, feats["mask0"], feats["mask1"],
        )
        if max_matches is not None:
            keep = top_per_item(b_ids, mconf, int(max_matches))
            b_ids, i_ids, j_ids, mconf = b_ids[keep], i_ids[keep], j_ids[keep], mconf[keep]
        fine = self.fine_predict(feats, b_ids, i_ids, j_ids)
        return {
            "kpts0": fine["kpts0"].float(), "kpts1": fine["kpts1"].float(), "conf": mconf.float(),
            "sigma2": fine["sigma2"].float(), "b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids,
        }

    # ------------------------------------------------------------------ growth
    def add_modality(self, name: str, init_from: str = "generic") -> list[str]:
        """Add a same-modal assistant for ``name`` and pair assistants with every existing modality.

        ``init_from="generic"``: the new assistants have a zero output layer, so the new modality
        starts as exactly the shared generic network (attention + generic FFN) and every existing
        modality's output is unchanged; ``init_from=<existing modality>``: copy that modality's
        assistants (a close sensor, e.g. a new SAR band from ``sar``). Returns the new pair keys.
        Modules are added in every layer of the coarse and the fine MIA transformers; ``cfg`` grows.
        """
        new = get_modality(name).name
        if new in self.cfg.modalities:
            raise ModalityError(f"the model already has modality {new!r}; fine-tune it instead of adding it")
        src = None
        if init_from not in (None, "generic"):
            src = get_modality(init_from).name
            if src not in self.cfg.modalities:
                raise ModalityError(
                    f"init_from={init_from!r} is not a modality of this model ({self.modalities}); use "
                    f"'generic' or one of them"
                )
        new_pairs = [pair_key(new, m) for m in self.cfg.modalities]
        self.coarse_mia.add_modality(new, new_pairs, src)
        self.fine_mia.add_modality(new, new_pairs, src)
        self.cfg = self.cfg.replace(
            modalities=self.cfg.modalities + (new,), pairs=tuple(self.cfg.pairs) + tuple(new_pairs)
        )
        log.info("added modality %s (init from %s) with pairs %s", new, src or "generic", new_pairs)
        return new_pairs
