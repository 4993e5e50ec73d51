"""Curves: MMA against the threshold (from metrics or an evaluation run) and training logs."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError
from ._base import _finish, _new_figure


def _mma_curve(v, thresholds):
    if isinstance(v, Mapping):
        thr = v.get("thresholds", thresholds)
        vals = v["mma"]
    else:
        thr, vals = thresholds, v
    vals = np.asarray(vals, float).reshape(-1)
    thr = np.arange(1, len(vals) + 1, dtype=float) if thr is None else np.asarray(thr, float).reshape(-1)
    if len(thr) != len(vals):
        raise ValueError(f"{len(vals)} MMA values but {len(thr)} thresholds")
    return thr, vals


def _from_evaluation(results: Mapping, set_name: str | None):
    """``{category: {matcher (n=..): mma}}`` and the thresholds from :func:`ufm_coreg.eval.runner.evaluate`
    output (``summary[matcher][set][category]["mma"]``)."""
    summary = results["summary"]
    sets = list(dict.fromkeys(s for per_set in summary.values() for s in per_set))
    if not sets:
        raise ValueError("the evaluation results hold no scored pairs")
    if set_name is None:
        set_name = sets[0]
    elif set_name not in sets:
        raise ValueError(f"no evaluation set {set_name!r} in the results; use one of {', '.join(sets)}")
    cats = [c for c in dict.fromkeys(c for ps in summary.values() for c in ps.get(set_name, {})) if c != "overall"]
    groups: dict = {}
    for cat in cats + (["overall"] if len(cats) != 1 else []):  # one category: "overall" is the same
        for name, per_set in summary.items():
            agg = per_set.get(set_name, {}).get(cat)
            if agg and agg.get("n_pairs") and agg.get("mma") is not None:
                groups.setdefault(cat, {})[f"{name} (n={agg['n_pairs']})"] = agg["mma"]
    thr = results.get("config", {}).get("mma_thresholds_px")
    return groups, thr, set_name


def plot_mma(
    results: Mapping,
    thresholds: Sequence[float] | None = None,
    *,
    set_name: str | None = None,
    title: str | None = None,
    path=None,
):
    """MMA curves: fraction of matches within t px of the ground truth, against t.

    ``results``: ``{method: values}`` (one panel), ``{group: {method: values}}`` (one panel per group,
    e.g. per SRIF category), or the dict returned by :func:`ufm_coreg.eval.runner.evaluate` (one panel
    per category of ``set_name``, default its first set, plus "overall" when there are several). ``values``: a sequence of MMA
    in [0, 1] at ``thresholds`` (default 1..N px), or a dict with ``mma`` (and optionally
    ``thresholds``), as :func:`ufm_coreg.eval.metrics.mma` computes. One Line2D per method per panel.
    """
    if not results:
        raise ValueError("plot_mma needs at least one method's results")
    if "summary" in results and isinstance(results["summary"], Mapping):
        groups, thr, set_name = _from_evaluation(results, set_name)
        thresholds = thresholds if thresholds is not None else thr
        title = title or f"mean matching accuracy, {set_name}"
    else:
        first = next(iter(results.values()))
        nested = isinstance(first, Mapping) and "mma" not in first
        groups = dict(results) if nested else {"": results}
    n = len(groups)
    if n == 0:
        raise ValueError("no MMA values to plot")
    ncol = min(n, 3)
    nrow = int(math.ceil(n / ncol))
    fig = _new_figure((4.2 * ncol, 3.4 * nrow))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, (gname, methods) in zip(axes, groups.items()):
        for mname, v in methods.items():
            thr, vals = _mma_curve(v, thresholds)
            ax.plot(thr, vals, marker="o", ms=3, label=str(mname))
        ax.set_ylim(0, 1.02)
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
        ax.set_xlabel("threshold (px)")
        ax.set_ylabel("MMA (fraction of matches)")
        if gname:
            ax.set_title(str(gname), fontsize=10)
        ax.legend(fontsize=8, loc="upper left")  # MMA rises with the threshold: this corner is free
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(title or "mean matching accuracy", fontsize=11)
    return _finish(fig, path)


def _log_records(log) -> list[dict]:
    if isinstance(log, (str, Path)):
        p = Path(log)
        if p.is_dir():
            p = p / "log.jsonl"
        if not p.exists():
            raise InputError(f"training log {p} not found; pass the log.jsonl in the run's --out folder")
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return [dict(r) for r in log]


def plot_training_log(
    log,
    *,
    losses: Sequence[str] = ("loss", "loss_c", "loss_f"),
    metrics: Sequence[str] = ("mma@1", "mma@3", "mma@5"),
    title: str | None = None,
    path=None,
):
    """Training curves from a ``ufm-coreg train``/``finetune`` log: losses against the optimiser step
    (left) and the validation metrics against the step (right).

    ``log``: the run's ``log.jsonl`` (or its folder), or the records themselves: dicts with
    ``event`` = ``"train"`` (``step`` and the ``losses`` keys) or ``"val"`` (``step`` and the
    ``metrics`` keys, in percent as the trainer's validation writes them). One Line2D per loss and
    per metric found.
    """
    recs = _log_records(log)
    train = [r for r in recs if r.get("event") == "train"]
    val = [r for r in recs if r.get("event") == "val"]
    if not train and not val:
        raise ValueError("the training log holds no 'train' or 'val' records")
    fig = _new_figure((10.0, 3.6))
    ax_l, ax_v = fig.subplots(1, 2)
    names = {"loss": "total", "loss_c": "coarse", "loss_f": "fine"}
    for k in losses:
        pts = [(r["step"], r[k]) for r in train if r.get(k) is not None]
        if pts:
            s, v = zip(*pts)
            ax_l.plot(s, v, marker="o", ms=3, label=names.get(k, k))
    ax_l.set_xlabel("optimiser step")
    ax_l.set_ylabel("training loss")
    ax_l.set_title("training loss", fontsize=10)
    ax_l.grid(alpha=0.3)
    if ax_l.lines:
        ax_l.legend(fontsize=8)
    for k in metrics:
        pts = [(r["step"], r[k]) for r in val if r.get(k) is not None]
        if pts:
            s, v = zip(*pts)
            ax_v.plot(s, v, marker="s", ms=4, label=k)
    ax_v.set_ylim(0, 102)
    ax_v.set_xlabel("optimiser step")
    ax_v.set_ylabel("validation (%)")
    n = val[-1].get("n_pairs") if val else None
    ax_v.set_title(f"validation{f' on {n} pairs' if n else ''}", fontsize=10)
    ax_v.grid(alpha=0.3)
    if ax_v.lines:
        ax_v.legend(fontsize=8)
    fig.suptitle(title or "training log", fontsize=11)
    return _finish(fig, path)
