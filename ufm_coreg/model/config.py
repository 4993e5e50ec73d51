"""UFM network configuration: one frozen dataclass, presets that only pick numbers.

``UFMConfig.preset("tiny" | "base" | "paper")`` gives the three sizes from the same code path;
``cfg.replace(**kw)`` changes fields; ``to_dict`` / ``from_dict`` (unknown keys rejected) are what the
weights file stores. This module does not import torch.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ..errors import ConfigError
from ..modalities import all_pair_keys, get_modality, known_modalities, pair_key

__all__ = ["UFMConfig", "PRESETS", "ATTENTION_KINDS", "INPUT_FEATURES"]

ATTENTION_KINDS = ("linear", "sdpa")
INPUT_FEATURES = ("intensity", "structure")


@dataclass(frozen=True)
class UFMConfig:
    """Every number of the UFM network. Shapes below: H×W input, coarse grid H/8×W/8, fine H/2×W/2.

    Modalities and pairs: ``modalities`` lists the same-modal (X-X) assistants; ``pairs`` lists the
    cross-modal (X-Y) assistants as canonical keys ``"a-b"`` (:func:`ufm_coreg.modalities.pair_key`);
    ``None`` means every pair of ``modalities``.
    """

    # --- modalities (assistant sets)
    modalities: tuple = tuple(known_modalities())
    pairs: tuple | None = None
    # --- input: "intensity" (the normalised image) or "structure" (its CFOG orientation channels,
    #     ufm_coreg.model.structure: a modality-invariant start for cross-sensor pairs)
    input_features: str = "intensity"
    structure_orientations: int = 9
    # --- backbone: CNN channels at 1/2, 1/4, 1/8; FPN width at 1/4
    backbone_dims: tuple = (16, 32, 64)
    fpn_dim: int = 32
    blocks_coarse: int = 1  #: residual blocks at 1/8
    # --- coarse MIA transformer (1/8 tokens)
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 4  #: L
    n_pair_layers: int = 2  #: M: the top M layers use the X-Y pair assistant
    ffn_dim: int = 128  #: hidden width of the generic FFN
    assistant_dim: int = 64  #: hidden width of each assistant FFN
    attention: str = "linear"  #: "linear" (LoFTR elu+1) or "sdpa" (softmax, torch SDPA)
    # --- fine stage (1/2 features, window of fine_window×fine_window around each coarse match)
    fine_dim: int = 32
    fine_heads: int = 2
    fine_layers: int = 2
    fine_pair_layers: int = 1
    fine_ffn_dim: int = 64
    fine_assistant_dim: int = 32
    fine_attention: str = "sdpa"
    fine_window: int = 6  #: even, so that the window is centred on the coarse cell centre
    # --- matching
    coarse_temperature: float = 0.1
    match_threshold: float = 0.2
    border_rm: int = 1  #: coarse cells removed at the border of the valid area
    # --- ablations (paper Table 8/9: B = without generic FFN, C = without assistant FFN)
    use_generic_ffn: bool = True
    use_assistant_ffn: bool = True

    def __post_init__(self) -> None:
        mods = tuple(get_modality(m).name for m in self.modalities)
        if len(set(mods)) != len(mods) or not mods:
            raise ConfigError(f"UFMConfig.modalities must be distinct and non-empty, got {self.modalities}")
        object.__setattr__(self, "modalities", mods)
        if self.pairs is None:
            pairs = tuple(all_pair_keys(list(mods)))
        else:
            pairs = []
            for p in self.pairs:
                a, _, b = str(p).partition("-")
                if not b or a not in mods or b not in mods or a == b:
                    raise ConfigError(
                        f"UFMConfig.pairs entry {p!r} is not a pair 'a-b' of two of the model's "
                        f"modalities {list(mods)}; fix the pairs list"
                    )
                pairs.append(pair_key(a, b))
            pairs = tuple(dict.fromkeys(pairs))
        object.__setattr__(self, "pairs", pairs)
        for name in ("backbone_dims",):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if len(self.backbone_dims) != 3:
            raise ConfigError("UFMConfig.backbone_dims needs three channel counts (1/2, 1/4, 1/8)")
        if self.input_features not in INPUT_FEATURES:
            raise ConfigError(
                f"UFMConfig.input_features must be one of {INPUT_FEATURES}, got {self.input_features!r}"
            )
        if self.structure_orientations < 2:
            raise ConfigError(f"UFMConfig.structure_orientations must be >= 2, got {self.structure_orientations}")
        for att in ("attention", "fine_attention"):
            if getattr(self, att) not in ATTENTION_KINDS:
                raise ConfigError(f"UFMConfig.{att} must be one of {ATTENTION_KINDS}, got {getattr(self, att)!r}")
        for d, h, what in ((self.d_model, self.n_heads, ""), (self.fine_dim, self.fine_heads, "fine_")):
            if d % h:
                raise ConfigError(f"UFMConfig.{what}dim {d} must be divisible by {what}heads {h}")
        if not 0 <= self.n_pair_layers <= self.n_layers or not 0 <= self.fine_pair_layers <= self.fine_layers:
            raise ConfigError("UFMConfig: pair layers (M) must lie between 0 and the layer count (L)")
        if self.fine_window < 2 or self.fine_window % 2:
            raise ConfigError(f"UFMConfig.fine_window must be even and >= 2, got {self.fine_window}")
        if not 0.0 <= self.match_threshold <= 1.0 or self.coarse_temperature <= 0:
            raise ConfigError("UFMConfig: match_threshold must be in [0, 1] and coarse_temperature > 0")

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def preset(cls, name: str = "tiny", **overrides: Any) -> "UFMConfig":
        """The named preset (``tiny`` default, ``base``, ``paper``), with optional field overrides."""
        key = str(name).lower()
        if key not in PRESETS:
            raise ConfigError(f"unknown UFM preset {name!r}; use one of: {', '.join(PRESETS)}")
        return cls.from_dict({**PRESETS[key], **overrides})

    def replace(self, **kw: Any) -> "UFMConfig":
        unknown = set(kw) - {f.name for f in fields(self)}
        if unknown:
            raise ConfigError(f"unknown UFMConfig field(s) {sorted(unknown)}; known: {[f.name for f in fields(self)]}")
        return replace(self, **kw)

    def to_dict(self) -> dict:
        """Plain builtins only (lists for tuples) — what the weights file stores."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> "UFMConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(
                f"unknown UFMConfig key(s) {sorted(unknown)}; known keys: {sorted(names)}"
            )
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**kw)

    # ------------------------------------------------------------------ derived
    @property
    def input_channels(self) -> int:
        """Channels the backbone's stem reads: 1 for intensity, the orientations for structure."""
        return self.structure_orientations if self.input_features == "structure" else 1

    def pair_layer_start(self, fine: bool = False) -> int:
        """Index of the first layer that uses the X-Y pair assistant (layers ``L-M .. L-1``)."""
        return (self.fine_layers - self.fine_pair_layers) if fine else (self.n_layers - self.n_pair_layers)


#: numbers only; every preset runs the same code
PRESETS: dict[str, dict] = {
    # fast on 2 CPU cores (>= 3 pairs/s at 512x512), trainable in a few CPU-hours at 256x256 crops
    "tiny": {},
    # a GPU-trainable middle size
    "base": dict(
        backbone_dims=(32, 64, 128), fpn_dim=64, blocks_coarse=2, d_model=128, n_heads=8, n_layers=6, n_pair_layers=2,
        ffn_dim=256, assistant_dim=128, fine_dim=64, fine_heads=4, fine_layers=2, fine_pair_layers=1,
        fine_ffn_dim=128, fine_assistant_dim=64,
    ),
    # the paper's size (9 layers, hidden 768); constructible, not trainable on this project's hardware
    "paper": dict(
        backbone_dims=(128, 196, 256), fpn_dim=196, blocks_coarse=2, d_model=768, n_heads=8, n_layers=9, n_pair_layers=3,
        ffn_dim=3072, assistant_dim=768, attention="linear", fine_dim=128, fine_heads=8, fine_layers=2,
        fine_pair_layers=1, fine_ffn_dim=256, fine_assistant_dim=128,
    ),
}
