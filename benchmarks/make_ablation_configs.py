"""Write the configs of the reduced ablation (issue #5, item 4; in the spirit of the paper's Tables 8/9).

Three arms, each trained from random initialisation with the **same number of optimiser steps**
(a step budget, not minutes, so that arms sharing the 2 cores get the same training):

- ``full``: the staged recipe (stage 1 optical -> stage 2 X-X assistants -> stage 3 X-Y pair
  assistants), the committed stage1/2/3 configs with their data, 400 + 300 + 300 steps;
- ``no-assistant``: the same three stages and data with the assistant FFNs switched off
  (``use_assistant_ffn: false``); stages 2 and 3 then train the shared network (attention,
  generic FFN, backbone, fine stage), since there are no assistants to train, lr 3e-4;
- ``no-staged``: everything trained at once on the union of the three stages' data, 1000 steps.

Validation is off during training; the arms are scored afterwards with ``ufm-coreg evaluate``.

    python benchmarks/make_ablation_configs.py        # writes ufm_coreg/configs/experiments/ablation/*.yaml
    bash benchmarks/run_ablation.sh                   # trains the three arms at once and evaluates them
"""
from __future__ import annotations

import copy
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
CFG = ROOT / "ufm_coreg" / "configs"
OUT = CFG / "experiments" / "ablation"
RUNS = "runs/ablation"  # logs, resume files and exports (not committed: see docs/MODEL.md)
STEPS = {1: 400, 2: 300, 3: 300}


def load(stage: int) -> dict:
    return yaml.safe_load((CFG / f"stage{stage}.yaml").read_text())


def common(cfg: dict, arm: str, name: str, steps: int, init: str | None) -> dict:
    cfg = copy.deepcopy(cfg)
    cfg["model"] = {"init": init} if init else {"preset": "tiny"}
    run = cfg["run"]
    run.update(max_steps=steps, max_minutes=600, threads=1, out=f"{RUNS}/{arm}/{name}",
               resume=f"{RUNS}/{arm}/{name}.resume.pt", export=f"{RUNS}/{arm}/{name}.pt", seed=0)
    cfg["optim"]["total_steps"] = "auto"
    cfg["validation"] = {"every_steps": 100000, "at_start": False, "sets": ["same-grid"], "limit": 1}
    return cfg


def no_assistant(cfg: dict, stage: int) -> dict:
    if "preset" in cfg["model"]:  # a fresh model (stage 1); later stages inherit it from their init
        cfg["model"]["overrides"] = {"use_assistant_ffn": False}
    if stage > 1:  # no assistants to train: the shared network trains on this stage's data
        cfg["stage"] = 1
        cfg.pop("schedule", None)
        cfg["optim"]["lr"] = 3.0e-4
    return cfg


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    header = ("# Reduced ablation arm (issue #5 item 4), written by benchmarks/make_ablation_configs.py; "
              "do not edit by hand.\n")
    stages = {s: load(s) for s in (1, 2, 3)}
    for arm in ("full", "no-assistant"):
        prev = None
        for s in (1, 2, 3):
            c = common(stages[s], arm, f"stage{s}", STEPS[s], prev)
            if arm == "no-assistant":
                c = no_assistant(c, s)
            (OUT / f"{arm}-stage{s}.yaml").write_text(header + yaml.safe_dump(c, sort_keys=False))
            prev = c["run"]["export"]
    # no-staged: one run, everything trains, the union of the three stages' sources
    c = common(stages[3], "no-staged", "all", sum(STEPS.values()), None)
    seen, sources = set(), []
    for s in (1, 2, 3):
        for src in stages[s]["data"]["sources"]:
            src = dict(src)
            base = src.get("name", src["kind"])
            n, k = base, 2
            while n in seen:
                n, k = f"{base}-{k}", k + 1
            src["name"] = n
            seen.add(n)
            sources.append(src)
    c["data"]["sources"] = sources
    c["schedule"] = {"extra": ["generic_ffn", "backbone", "fine", "other"]}
    c["optim"]["lr"] = stages[1]["optim"]["lr"]
    c["optim"]["warmup_steps"] = stages[1]["optim"]["warmup_steps"]
    c["augment"] = stages[1]["augment"]
    (OUT / "no-staged.yaml").write_text(header + yaml.safe_dump(c, sort_keys=False))
    print("wrote", sorted(p.name for p in OUT.glob("*.yaml")))


if __name__ == "__main__":
    main()
