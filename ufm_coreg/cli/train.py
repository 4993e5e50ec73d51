"""``ufm-coreg train`` (one stage of the staged pre-training) and ``ufm-coreg finetune`` (§3.4).

Both are thin: options -> a validated :class:`~ufm_coreg.train.config.TrainConfig` -> one
:class:`~ufm_coreg.train.trainer.Trainer` -> a summary. Training resumes from the stage's resume
checkpoint by default (``--no-resume`` starts afresh); Ctrl-C writes the checkpoint and exits 130.
"""
from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import click

from .options import setup_logging

__all__ = ["train", "finetune"]


def _common(f):
    f = click.option("--json", "json_summary", is_flag=True, help="Print the final summary as JSON on stdout.")(f)
    f = click.option("--progress", type=click.Choice(["bar", "json", "none"]), default=None,
                     help="Progress on stderr: a bar with loss and rate (default on a terminal), JSON lines, "
                     "or none. The JSONL log in OUT is written in every case.")(f)
    f = click.option("-q", "--quiet", count=True, help="Less output.")(f)
    f = click.option("-v", "--verbose", count=True, help="More output (-v info, -vv debug and tracebacks).")(f)
    f = click.option("--data-root", type=click.Path(file_okay=False), default=None,
                     help="Folder the data sources are relative to (default: the config's data.root, else "
                     "../shared/data or $UFM_COREG_DATA).")(f)
    f = click.option("--threads", type=int, default=None, help="CPU threads for torch (default: the config's, 2).")(f)
    f = click.option("--seed", type=int, default=None, help="Random seed (default: the config's).")(f)
    f = click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
                     help="Where to train (default auto: CUDA when present).")(f)
    f = click.option("--max-steps", type=int, default=None, help="Stop after this many optimiser steps in total.")(f)
    f = click.option("--max-minutes", type=float, default=None,
                     help="Wall-time budget of the stage in minutes, summed over resumed sessions.")(f)
    f = click.option("--export", "export_path", type=click.Path(dir_okay=False), default=None,
                     help="Weights file written at the end (default: the config's run.export, else OUT/weights.pt).")(f)
    f = click.option("--resume/--no-resume", default=True, show_default=True,
                     help="Continue from the resume checkpoint when it exists.")(f)
    f = click.option("--out", type=click.Path(file_okay=False), default=None,
                     help="Folder of the JSONL log (and the resume checkpoint unless the config names one).")(f)
    return f


def _run_overrides(out, max_minutes, max_steps, device, seed, threads, export_path) -> dict:
    run: dict = {}
    for key, val in (("out", out), ("max_minutes", max_minutes), ("max_steps", max_steps), ("device", device),
                     ("seed", seed), ("threads", threads), ("export", export_path)):
        if val is not None:
            run[key] = val
    if out is not None:
        run.setdefault("resume", str(Path(out) / "resume.pt"))
    return run


class _Progress:
    """tqdm bar (steps when max_steps is known, else minutes) with loss, pairs/s and lr."""

    def __init__(self, mode: str | None, cfg, start_step: int, start_min: float, quiet: int):
        if mode is None:
            mode = "bar" if (sys.stderr.isatty() and not quiet) else "none"
        self.mode = mode
        self.bar = None
        self.ema = None
        run = cfg.run
        if mode == "bar":
            from tqdm import tqdm

            if run.max_steps:
                self.unit, total, n = "step", run.max_steps, start_step
            else:
                self.unit, total, n = "min", run.max_minutes or None, round(start_min, 2)
            self.bar = tqdm(total=total, initial=n, desc=f"train {cfg.schedule.name}", unit=self.unit,
                            file=sys.stderr, dynamic_ncols=True, leave=True)

    def __call__(self, rec: dict):
        if self.mode == "json":
            sys.stderr.write(json.dumps(rec) + "\n")
            sys.stderr.flush()
            return
        if self.bar is None:
            return
        if rec["event"] == "train":
            self.ema = rec["loss"] if self.ema is None else 0.95 * self.ema + 0.05 * rec["loss"]
            if self.unit == "step":
                self.bar.n = rec["step"]
            else:
                self.bar.n = round(rec["elapsed_min"], 2)
            self.bar.set_postfix_str(
                f"step {rec['step']} loss {self.ema:.3f} (c {rec['loss_c']:.3f} f {rec['loss_f']:.3f}) "
                f"{rec['pairs_per_s']:.2f} pairs/s lr {rec['lr']:.1e}", refresh=False)
            self.bar.refresh()
        elif rec["event"] == "val":
            self.bar.write(f"ufm-coreg: validation at step {rec['step']}: " + _val_line(rec))
        elif rec["event"] == "export":
            self.bar.write(f"ufm-coreg: exported {rec['path']} (sha256 {rec['sha256']})")

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _val_line(v: dict | None) -> str:
    if not v:
        return "no validation"
    keys = ["mma@1", "mma@3", "mma@5", "auc@3", "auc@5", "auc@10", "matches"]
    return ", ".join(f"{k} {v[k]}" for k in keys if k in v) + f" ({v.get('n_pairs', 0)} pairs)"


def _execute(cfg, resume: bool, data_root, progress, verbose, quiet, json_summary):
    from ..errors import UfmError
    from ..train.trainer import Trainer

    import signal

    def _term(signum, frame):  # `kill PID` checkpoints like Ctrl-C does
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, _term)
    except ValueError:  # not in the main thread (e.g. some test runners): keep the default
        pass
    setup_logging(verbose, quiet)
    bar = None
    try:
        trainer = Trainer(cfg, resume=resume, data_root=data_root)
        bar = _Progress(progress, cfg, trainer.step, trainer.elapsed / 60.0, quiet)
        summary = trainer.fit(callback=bar)
    except UfmError as exc:
        if bar is not None:
            bar.close()
        if verbose >= 2:
            click.echo(traceback.format_exc(), err=True, nl=False)
        click.echo(f"ufm-coreg: error: {str(exc).splitlines()[0]}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        click.echo("ufm-coreg: interrupted; the resume checkpoint was written, rerun the same command to "
                   "continue", err=True)
        sys.exit(130)
    if bar is not None:
        bar.close()
    if json_summary:
        click.echo(json.dumps(summary))
        return
    if not quiet:
        click.echo(f"stage {cfg.schedule.name}: {summary['reason']} at step {summary['step']} "
                   f"after {summary['minutes']:.1f} min")
        click.echo(f"validation: {_val_line(summary.get('validation'))}")
        if "export" in summary:
            if summary.get("best"):
                b = summary["best"]
                click.echo(f"kept the best validation: {b['metric']} {b['value']:.1f} at step {b['step']}")
            click.echo(f"weights: {summary['export']}")
            click.echo(f"sha256: {summary['sha256']}")
        click.echo(f"resume checkpoint: {summary['resume']}")


@click.command("train")
@click.option("--stage", type=click.Choice(["1", "2", "3"]), default=None,
              help="Pre-training stage: 1 attention + generic FFN on optical pairs, 2 X-X assistants "
              "(attention frozen), 3 X-Y assistants (attention unfrozen). Must agree with the config's 'stage'.")
@click.option("--config", "config_path", required=True,
              help="YAML training config, or the name of a packaged one (stage1, stage2, stage3, smoke).")
@_common
def train(stage, config_path, out, resume, export_path, max_minutes, max_steps, device, seed, threads, data_root,
          verbose, quiet, progress, json_summary):
    """Run one stage of UFM's staged pre-training (paper §3.3) from a YAML config.

    \b
    ufm-coreg train --stage 1 --config stage1          # the packaged recipe, resumable
    ufm-coreg train --stage 1 --config my.yaml --max-minutes 10 --out runs/s1
    """
    from ..errors import ConfigError
    from ..train.config import load_config

    setup_logging(verbose, quiet)
    try:
        cfg = load_config(config_path)
        want = {"1": "stage1", "2": "stage2", "3": "stage3"}.get(stage)
        if want and cfg.schedule.name != want:
            if cfg.source and _has_stage_key(cfg.source):
                raise ConfigError(f"--stage {stage} disagrees with {cfg.source} (stage {cfg.schedule.name}); "
                                  "pass the matching config or fix --stage")
            cfg = cfg.with_overrides(schedule={"name": want})
        cfg = cfg.with_overrides(run=_run_overrides(out, max_minutes, max_steps, device, seed, threads, export_path))
    except ConfigError as exc:
        click.echo(f"ufm-coreg: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    _execute(cfg, resume, data_root, progress, verbose, quiet, json_summary)


def _has_stage_key(path: str) -> bool:
    import yaml

    try:
        return "stage" in (yaml.safe_load(Path(path).read_text()) or {})
    except (OSError, yaml.YAMLError):
        return False


def _data_sources(data: str, mods: tuple[str, str]) -> tuple[list[dict], dict]:
    """``--data`` -> (training sources, validation overrides)."""
    from ..datasets import SRIF_MODALITIES
    from ..errors import ConfigError

    p = Path(data).expanduser().resolve()
    if p.is_file() and p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        d = yaml.safe_load(p.read_text()) or {}
        if not isinstance(d, dict) or "sources" not in d:
            raise ConfigError(f"{p}: a data file needs a 'sources' list (same schema as data.sources)")
        return list(d["sources"]), {}
    if p.is_file() and p.suffix.lower() == ".csv":
        return [{"kind": "landmarks", "csv": str(p), "modalities": list(mods)}], {"sets": ()}
    if p.is_dir():
        if p.name in SRIF_MODALITIES and list(p.glob("gt_*.txt")):
            # a SRIF category: train on pairs 1-140 only; validate on its 141-160 (product regime)
            return ([{"kind": "srif", "root": str(p.parent), "categories": [p.name], "split": "train"}],
                    {"sets": ("srif-product",), "categories": (p.name,)})
        if list(p.glob("gt_*.txt")):
            return [{"kind": "pair_folder", "path": str(p), "modalities": list(mods)}], {"sets": ()}
    raise ConfigError(f"--data {data}: give a SRIF-style folder (pair<i>_1.*, pair<i>_2.*, gt_<i>.txt), a "
                      "landmark CSV (image_a,image_b,x_a,y_a,x_b,y_b) or a YAML file with 'sources'")


@click.command("finetune")
@click.option("--from", "init", required=True,
              help="Weights to start from: a weights file (e.g. a stage-2 or stage-3 export) or a registered name.")
@click.option("--modalities", required=True, help="Modalities of the two images, e.g. optical,sar.")
@click.option("--data", required=True,
              help="Training data: a SRIF-style folder, a landmark CSV, or a YAML file with a 'sources' list.")
@click.option("--fraction", type=float, default=0.1, show_default=True,
              help="Deterministic fraction of the data's pairs used for fine-tuning (paper: about 1/10).")
@click.option("--config", "config_path", default="finetune_example", show_default=True,
              help="YAML config with the other settings (optimiser, augmentation, budget, validation).")
@_common
def finetune(init, modalities, data, fraction, config_path, out, resume, export_path, max_minutes, max_steps,
             device, seed, threads, data_root, verbose, quiet, progress, json_summary):
    """Fine-tune only the assistants of a modality pair on a fraction of a data set (paper §3.4).

    Attention and the generic FFN stay frozen; the X-X assistants of both modalities and, for two
    different modalities, the X-Y pair assistant train.

    \b
    ufm-coreg finetune --from stage2.pt --modalities optical,sar \\
        --data ../shared/data/srif/Optical-SAR --fraction 0.1 --out runs/ft-optsar
    """
    from ..errors import ConfigError
    from ..modalities import get_modality, pair_key
    from ..train.config import load_config

    setup_logging(verbose, quiet)
    try:
        mods = [get_modality(m.strip()).name for m in modalities.split(",") if m.strip()]
        if len(mods) != 2:
            raise ConfigError("--modalities needs two names, e.g. optical,sar (or sar,sar)")
        if not 0 < fraction <= 1:
            raise ConfigError(f"--fraction must be in (0, 1], got {fraction}")
        sources, val = _data_sources(data, (mods[0], mods[1]))
        pairs = [pair_key(*mods)] if mods[0] != mods[1] else []
        upd = {
            "stage": "finetune",
            "model": {"init": init},
            "schedule": {"name": "finetune", "modalities": sorted(set(mods)), "pairs": pairs},
            "data": {"sources": sources, "fraction": fraction},
            "run": _run_overrides(out, max_minutes, max_steps, device, seed, threads, export_path),
        }
        if val:
            upd["validation"] = val
        if data_root:
            upd["data"]["root"] = data_root
        cfg = load_config(config_path, upd)
    except ConfigError as exc:
        click.echo(f"ufm-coreg: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    _execute(cfg, resume, data_root, progress, verbose, quiet, json_summary)
