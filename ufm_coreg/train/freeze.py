"""Freeze schedules of the staged pre-training (§3.3) and of fine-tuning (§3.4), by parameter name.

Every parameter belongs to one group, read off its name (DESIGN.md "UFM model contract"):

============== ==========================================================================
group          names
============== ==========================================================================
assistant:X    ``...assistants.<X>.*``                    (same-modal X-X FFN, coarse and fine)
pair:A__B      ``...pair_assistants.<a>__<b>.*``          (cross-modal X-Y FFN)
attention      ``...attn*.*``, ``...norm1.*``             (shared self + cross attention)
generic_ffn    ``...ffn_generic.*``, ``...norm2.*``       (generic FFN and its LayerNorm)
backbone       ``backbone.*``                              (CNN + FPN)
fine           ``fine_*`` not matched above               (fine-stage projections, heads)
other          anything else                               (coarse projections, temperatures, ...)
============== ==========================================================================

Schedules (what trains; everything else is frozen: ``requires_grad=False``, left out of the
optimiser, and modules whose parameters are all frozen are kept in eval mode so that norms with
running statistics do not drift):

- ``stage1``: attention, generic FFN, backbone, fine, other — on optical pairs. Assistants are frozen
  (their output layers start at zero, so the network is the generic one).
- ``stage2``: the X-X assistants of the given modalities only (attention, generic FFN, backbone,
  fine, other frozen). Modalities are independent: only the assistant of the modality in a batch
  receives a gradient.
- ``stage3``: attention + the X-X, Y-Y assistants and the X-Y pair assistants of the given pairs,
  trained together; generic FFN, backbone, fine, other frozen (``extra`` may add groups, e.g.
  ``backbone``, when a recipe measures it helps; ``frozen`` may keep a group out, e.g. ``attention``, or ``assistants``: all X-X assistants).
- ``finetune``: only the assistants relevant to the given modalities/pairs (attention and generic
  FFN frozen), as in §3.4.
"""
from __future__ import annotations

import logging
import re
from typing import Iterable, Sequence

from ..errors import ConfigError
from ..modalities import pair_key

log = logging.getLogger(__name__)

__all__ = ["param_group", "group_names", "trainable_groups", "apply_schedule", "set_train_mode",
           "SCHEDULES", "count_parameters"]

SCHEDULES = ("stage1", "stage2", "stage3", "finetune")

_RE_ASSIST = re.compile(r"(?:^|\.)assistants\.([A-Za-z0-9_]+?)\.")
_RE_PAIR = re.compile(r"(?:^|\.)pair_assistants\.([A-Za-z0-9]+__[A-Za-z0-9]+)\.")
_RE_ATTN = re.compile(r"(?:^|\.)(?:attn[A-Za-z0-9_]*|norm1)\.")
_RE_GEN = re.compile(r"(?:^|\.)(?:ffn_generic|norm2)\.")


def param_group(name: str) -> str:
    """Group of a parameter (see the module table)."""
    m = _RE_PAIR.search(name)
    if m:
        return f"pair:{m.group(1)}"
    m = _RE_ASSIST.search(name)
    if m:
        return f"assistant:{m.group(1)}"
    if _RE_ATTN.search(name):
        return "attention"
    if _RE_GEN.search(name):
        return "generic_ffn"
    if name.startswith("backbone."):
        return "backbone"
    if name.startswith("fine_"):
        return "fine"
    return "other"


def group_names(model) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for n, _ in model.named_parameters():
        out.setdefault(param_group(n), []).append(n)
    return out


def _pair_module_key(p: str) -> str:
    a, _, b = p.partition("-")
    return pair_key(a, b).replace("-", "__")


def trainable_groups(schedule: str, modalities: Sequence[str] = (), pairs: Sequence[str] = (),
                     extra: Iterable[str] = (), frozen: Iterable[str] = ()) -> set[str]:
    """The set of groups a schedule trains. ``pairs`` are canonical keys ``"a-b"`` (or ``"a__b"``)."""
    if schedule not in SCHEDULES:
        raise ConfigError(f"unknown schedule {schedule!r}; use one of {', '.join(SCHEDULES)}")
    mods = {str(m) for m in modalities}
    pkeys = {_pair_module_key(p.replace("__", "-")) for p in pairs}
    for p in pkeys:
        mods |= set(p.split("__"))
    if schedule == "stage1":
        g = {"attention", "generic_ffn", "backbone", "fine", "other"}
    elif schedule == "stage2":
        if not mods:
            raise ConfigError("stage 2 trains X-X assistants: give the modalities it trains")
        g = {f"assistant:{m}" for m in mods}
    elif schedule == "stage3":
        if not pkeys:
            raise ConfigError("stage 3 trains X-Y assistants: give the modality pairs it trains")
        g = {"attention"} | {f"assistant:{m}" for m in mods} | {f"pair:{p}" for p in pkeys}
    else:
        if not mods:
            raise ConfigError("fine-tuning trains assistants: give the modalities (and pairs) to tune")
        g = {f"assistant:{m}" for m in mods} | {f"pair:{p}" for p in pkeys}
    allowed_extra = {"attention", "generic_ffn", "backbone", "fine", "other"}
    for e in extra:
        if e not in allowed_extra:
            raise ConfigError(f"unknown extra trainable group {e!r}; use some of {sorted(allowed_extra)}")
        g.add(e)
    for f in frozen:
        if f == "assistants":  # every same-modal (X-X) assistant: only the pair assistants train
            g = {x for x in g if not x.startswith("assistant:")}
        elif f in allowed_extra or f.startswith("assistant:") or f.startswith("pair:"):
            g.discard(f)
        else:
            raise ConfigError(f"unknown frozen group {f!r}; use some of {sorted(allowed_extra)}, assistants, "
                              "assistant:<modality> or pair:<a>__<b>")
    return g


def apply_schedule(model, schedule: str, modalities: Sequence[str] = (), pairs: Sequence[str] = (),
                   extra: Iterable[str] = (), frozen: Iterable[str] = ()) -> list:
    """Set ``requires_grad`` by schedule; returns the trainable parameters (the optimiser's list).

    Raises ConfigError when a requested assistant does not exist in the model (e.g. a pair the
    model was built without) or when nothing would train.
    """
    groups = trainable_groups(schedule, modalities, pairs, extra, frozen)
    present = {param_group(n) for n, _ in model.named_parameters()}
    missing = sorted(g for g in groups if (g.startswith("assistant:") or g.startswith("pair:")) and g not in present)
    if missing:
        raise ConfigError(f"the model has no parameters for {missing}; build it with those modalities/pairs "
                          "(UFMConfig.modalities / pairs) or fix the training config")
    params = []
    for n, p in model.named_parameters():
        on = param_group(n) in groups
        p.requires_grad_(on)
        if on:
            params.append(p)
    if not params:
        raise ConfigError(f"schedule {schedule} leaves nothing to train in this model")
    log.info("schedule %s: training %s (%d tensors, %d values)", schedule, sorted(groups), len(params),
             sum(p.numel() for p in params))
    return params


def set_train_mode(model) -> None:
    """``model.train()``, then eval mode for every module whose parameters are all frozen (so that
    BatchNorm running statistics of a frozen backbone stay bit-identical)."""
    model.train()
    live = {param_group(n) for n, p in model.named_parameters() if p.requires_grad}
    for name, m in model.named_modules():
        ps = list(m.parameters(recurse=True))
        if ps and not any(p.requires_grad for p in ps):
            m.eval()
        elif not ps and getattr(m, "track_running_stats", False) and param_group(name + ".x") not in live:
            m.eval()  # a norm without affine parameters inside a frozen group


def count_parameters(model, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
