"""Freeze schedules: frozen parameters (and BatchNorm statistics) bit-identical after AdamW steps with
weight decay; trainable ones changed."""
from __future__ import annotations

import pytest
import torch

from ufm_coreg.errors import ConfigError
from ufm_coreg.train.freeze import param_group, trainable_groups
from ufm_coreg.train.trainer import Trainer

from _ufm_train_helpers import make_cfg

SAR = [{"kind": "images", "paths": ["sar.png"], "modality": "sar"}]
OPT_SAR = [{"kind": "same_grid", "a": {"path": "opt.png", "modality": "optical"},
            "b": {"path": "sar.png", "modality": "sar"}}]


def test_param_group_names():
    assert param_group("backbone.layer1.conv.weight") == "backbone"
    assert param_group("coarse_mia.layers.0.attn_self.q.weight") == "attention"
    assert param_group("coarse_mia.layers.3.norm1.weight") == "attention"
    assert param_group("fine_mia.layers.0.attn_cross.v.weight") == "attention"
    assert param_group("coarse_mia.layers.0.ffn_generic.fc1.weight") == "generic_ffn"
    assert param_group("coarse_mia.layers.0.norm2.bias") == "generic_ffn"
    assert param_group("coarse_mia.layers.1.assistants.sar.fc2.weight") == "assistant:sar"
    assert param_group("fine_mia.layers.0.pair_assistants.optical__sar.fc1.bias") == "pair:optical__sar"
    assert param_group("fine_merge.weight") == "fine"
    assert param_group("fine_pos") == "fine"
    assert param_group("something_else") == "other"


def test_schedule_errors():
    with pytest.raises(ConfigError):
        trainable_groups("stage2")
    with pytest.raises(ConfigError):
        trainable_groups("stage3", modalities=["sar"])
    with pytest.raises(ConfigError):
        trainable_groups("stage7")
    g = trainable_groups("stage3", pairs=["sar-optical"])
    assert g == {"attention", "assistant:optical", "assistant:sar", "pair:optical__sar"}


def _snapshot(model):
    params = {n: p.detach().clone() for n, p in model.named_parameters()}
    bufs = {n: b.detach().clone() for n, b in model.named_buffers()}
    return params, bufs


def _run(cfg, steps=3):
    tr = Trainer(cfg, resume=False)
    before, bufs = _snapshot(tr.model)
    for _ in range(steps):
        tr.train_step()
    after, bufs_after = _snapshot(tr.model)
    changed = {n for n in before if not torch.equal(before[n], after[n])}
    bufs_changed = {n for n in bufs if not torch.equal(bufs[n], bufs_after[n])}
    groups = {n: param_group(n) for n in before}
    return tr, changed, bufs_changed, groups


def _check(changed, groups, trainable, must_change):
    for n, g in groups.items():
        if g not in trainable:
            assert n not in changed, f"frozen parameter {n} ({g}) changed"
    for g in must_change:
        assert any(groups[n] == g for n in changed), f"no parameter of trainable group {g} changed"


def test_stage1_schedule(synth_root):
    tr, changed, bufs, groups = _run(make_cfg(synth_root, "stage1"))
    trainable = {"attention", "generic_ffn", "backbone", "fine", "other"}
    _check(changed, groups, trainable, ["attention", "generic_ffn", "backbone", "fine"])
    assert not any(g.startswith("assistant") or g.startswith("pair") for n, g in groups.items() if n in changed)
    assert bufs  # BatchNorm statistics of the (trained) backbone move


def test_stage2_schedule(synth_root):
    tr, changed, bufs, groups = _run(make_cfg(synth_root, "stage2", SAR))
    assert tr.schedule_modalities == ["sar"]
    _check(changed, groups, {"assistant:sar"}, ["assistant:sar"])
    # both MIA transformers' SAR assistants learn (coarse and fine stage)
    assert any(n.startswith("coarse_mia") for n in changed) and any(n.startswith("fine_mia") for n in changed)
    assert not bufs, f"frozen backbone statistics changed: {sorted(bufs)[:3]}"


def test_stage3_schedule(synth_root):
    tr, changed, bufs, groups = _run(make_cfg(synth_root, "stage3", OPT_SAR))
    assert tr.schedule_pairs == ["optical-sar"]
    trainable = {"attention", "assistant:optical", "assistant:sar", "pair:optical__sar"}
    _check(changed, groups, trainable, sorted(trainable))
    assert not bufs


def test_stage3_with_frozen_attention(synth_root):
    tr, changed, bufs, groups = _run(make_cfg(synth_root, "stage3", OPT_SAR, schedule={"frozen": ["attention"]}))
    trainable = {"assistant:optical", "assistant:sar", "pair:optical__sar"}
    _check(changed, groups, trainable, sorted(trainable))
    assert not any(groups[n] == "attention" for n in changed)
    tr, changed, bufs, groups = _run(make_cfg(synth_root, "stage3", OPT_SAR,
                                              schedule={"frozen": ["attention", "assistants"]}))
    _check(changed, groups, {"pair:optical__sar"}, ["pair:optical__sar"])
    with pytest.raises(ConfigError, match="unknown frozen group 'attn'"):
        trainable_groups("stage3", pairs=["optical-sar"], frozen=["attn"])


def test_finetune_schedule(synth_root):
    tr, changed, bufs, groups = _run(make_cfg(synth_root, "finetune", OPT_SAR))
    trainable = {"assistant:optical", "assistant:sar", "pair:optical__sar"}
    _check(changed, groups, trainable, sorted(trainable))
    assert not any(groups[n] in ("attention", "generic_ffn") for n in changed)
    assert not bufs


def test_optimizer_holds_only_trainable(synth_root):
    tr = Trainer(make_cfg(synth_root, "stage2", SAR), resume=False)
    ids = {id(p) for g in tr.optimizer.param_groups for p in g["params"]}
    for n, p in tr.model.named_parameters():
        assert (id(p) in ids) == p.requires_grad == (param_group(n) == "assistant:sar")
