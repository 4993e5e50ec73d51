"""Write evaluation results: ``results.json``, a markdown table ``results.md`` and MMA-curve PNGs.

matplotlib is imported only in :func:`plot_mma` (Agg canvas, no pyplot state).
"""
from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path

__all__ = ["markdown_table", "write_results", "plot_mma"]

log = logging.getLogger(__name__)

_COLUMNS = [
    ("pairs", "n_pairs", "{:d}"),
    ("AUC@3", "auc@3", "{:.1f}"),
    ("AUC@5", "auc@5", "{:.1f}"),
    ("AUC@10", "auc@10", "{:.1f}"),
    ("MMA@1", "mma@1", "{:.3f}"),
    ("MMA@3", "mma@3", "{:.3f}"),
    ("MMA@5", "mma@5", "{:.3f}"),
    ("med. CE px", "median_corner_error", "{:.1f}"),
    ("success", "success_rate", "{:.0%}"),
    ("matches", "matches_per_pair", "{:.0f}"),
    ("inliers", "inliers_per_pair", "{:.0f}"),
    ("HV_rmse", "HV_rmse", "{:.2f}"),
    ("s/pair", "time_per_pair_s", "{:.3f}"),
    ("FPS", "fps", "{:.1f}"),
    ("MB", "weights_mb", "{:.1f}"),
]


def _fmt(value, spec: str) -> str:
    if value is None:
        return "–"
    if isinstance(value, float) and not math.isfinite(value):
        return "inf" if value > 0 else ("nan" if math.isnan(value) else "-inf")
    try:
        return spec.format(value)
    except (ValueError, TypeError):
        return str(value)


def markdown_table(results: dict) -> str:
    """One markdown table per evaluation set: a row per (category, matcher), then the overall rows.
    AUC in percent of corner error (SuperGlue convention), MMA as fractions, CE = corner error."""
    summary = results["summary"]
    sets = list(dict.fromkeys(s for per_set in summary.values() for s in per_set))
    lines = []
    for set_name in sets:
        lines.append(f"### {set_name}")
        lines.append("")
        head = ["category", "matcher"] + [c[0] for c in _COLUMNS]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] * 2 + ["---:"] * len(_COLUMNS)) + "|")
        cats = list(dict.fromkeys(c for per_set in summary.values() for c in per_set.get(set_name, {})
                                  if c != "overall")) + ["overall"]
        for cat in cats:
            for name, per_set in summary.items():
                agg = per_set.get(set_name, {}).get(cat)
                if not agg or not agg.get("n_pairs"):
                    continue
                label = f"**{cat}**" if cat == "overall" else cat
                cells = [label, name] + [_fmt(agg.get(key), spec) for _, key, spec in _COLUMNS]
                lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    cfg = results.get("config", {})
    lines.append(
        f"Corner error of the MAGSAC {cfg.get('fit_model', 'homography')} ({cfg.get('ransac_threshold_px', 3)} px) fitted on each "
        f"matcher's putative matches; success = corner error < {cfg.get('success_px', 10)} px; AUC in percent; "
        f"rotation search: {_angles(cfg) if cfg.get('rotation_search') else 'off'}."
    )
    for note in results.get("notes", []):
        lines.append("")
        lines.append(f"Note: {note}")
    return "\n".join(lines) + "\n"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()


def plot_mma(results: dict, set_name: str, path: Path) -> Path:
    """One PNG for ``set_name``: a panel per category (plus "overall") with an MMA curve per matcher."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    summary = results["summary"]
    thresholds = results.get("config", {}).get("mma_thresholds_px", list(range(1, 11)))
    cats = list(dict.fromkeys(c for per_set in summary.values() for c in per_set.get(set_name, {})
                              if c != "overall")) + ["overall"]
    ncol = min(3, len(cats))
    nrow = math.ceil(len(cats) / ncol)
    fig = Figure(figsize=(4.2 * ncol, 3.4 * nrow), dpi=110)
    FigureCanvasAgg(fig)
    markers = "osd^v<>pX*"
    for k, cat in enumerate(cats):
        ax = fig.add_subplot(nrow, ncol, k + 1)
        for j, (name, per_set) in enumerate(summary.items()):
            agg = per_set.get(set_name, {}).get(cat)
            if not agg or not agg.get("n_pairs"):
                continue
            ax.plot(thresholds, agg["mma"], marker=markers[j % len(markers)], ms=4, lw=1.5,
                    label=f"{name} (n={agg['n_pairs']})")
        ax.set_title(cat, fontsize=10)
        ax.set_xlim(thresholds[0] - 0.2, thresholds[-1] + 0.2)
        ax.set_ylim(0, 1.03)
        ax.set_xticks(thresholds)
        ax.grid(alpha=0.3)
        ax.set_xlabel("threshold (px)", fontsize=9)
        ax.set_ylabel("MMA", fontsize=9)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"Mean matching accuracy, {set_name}", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    path = Path(path)
    fig.savefig(path)
    return path


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def write_results(results: dict, out_dir, plots: bool = True) -> dict:
    """Write ``results.json`` (inf as the string "inf", NaN as null), ``results.md`` and one
    ``mma_<set>.png`` per evaluation set into ``out_dir``. Returns ``{kind: path}``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    p = out / "results.json"
    p.write_text(json.dumps(_json_safe(results), indent=1))
    written["json"] = p
    p = out / "results.md"
    p.write_text(markdown_table(results))
    written["markdown"] = p
    if plots:
        sets = list(dict.fromkeys(s for per_set in results["summary"].values() for s in per_set))
        for s in sets:
            written[f"mma:{s}"] = plot_mma(results, s, out / f"mma_{_slug(s)}.png")
    return written


def _angles(cfg: dict) -> str:
    angles = cfg.get("rotation_angles") or []
    return "on, image1 at " + "/".join(f"{a:g}" for a in angles) + "°" if angles else "on"
