"""Kill and resume reproduce the same loss curve as an uninterrupted run."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ufm_coreg.train.checkpoint import load_resume
from ufm_coreg.train.trainer import Trainer

from _ufm_train_helpers import make_cfg

N, K = 8, 3


def _losses(log_path):
    out = {}
    for line in log_path.read_text().splitlines():
        r = json.loads(line)
        if r["event"] == "train":
            out[r["step"]] = (r["loss"], r["loss_c"], r["loss_f"])
    return out


def test_kill_and_resume_same_curve(synth_root, tmp_path):
    run = {"max_steps": N, "log_every": 1, "checkpoint_every_steps": K, "seed": 7}
    straight = make_cfg(synth_root, "stage1", run={**run, "out": str(tmp_path / "a")})
    tr = Trainer(straight, resume=False)
    tr.fit(export=False)
    ref = _losses(tmp_path / "a" / "log.jsonl")
    assert sorted(ref) == list(range(1, N + 1))

    # second run: stopped after K steps ("killed" right after its checkpoint), then a fresh trainer
    cfg_b = make_cfg(synth_root, "stage1", run={**run, "out": str(tmp_path / "b")})
    tr = Trainer(cfg_b, resume=False)
    def stop():
        return tr.step >= K

    s = tr.fit(should_stop=stop, export=False)
    assert s["reason"] == "stopped" and s["step"] == K
    # simulate work lost after the checkpoint: a few extra steps that the kill throws away
    tr.train_step()
    tr._log({"event": "train", "step": K + 1, "loss": -1.0, "loss_c": -1.0, "loss_f": -1.0})
    del tr
    state = load_resume(tmp_path / "b" / "resume.pt")
    assert state["step"] == K
    tr2 = Trainer(cfg_b, resume=True)
    assert tr2.step == K
    s2 = tr2.fit(export=False)
    assert s2["step"] == N
    got = _losses(tmp_path / "b" / "log.jsonl")
    assert sorted(got) == list(range(1, N + 1))  # the lost step's line was dropped on resume
    for step in range(1, N + 1):
        np.testing.assert_allclose(got[step], ref[step], rtol=0, atol=1e-6)
    # and the final models agree
    sa = load_resume(tmp_path / "a" / "resume.pt")["model"]
    sb = load_resume(tmp_path / "b" / "resume.pt")["model"]
    for k in sa:
        assert torch.allclose(sa[k].float(), sb[k].float(), atol=1e-6), k


def test_checkpoint_contents(synth_root, tmp_path):
    cfg = make_cfg(synth_root, "stage1", run={"max_steps": 2, "out": str(tmp_path / "c")})
    tr = Trainer(cfg, resume=False)
    s = tr.fit()
    st = load_resume(tmp_path / "c" / "resume.pt")
    for key in ("model", "optimizer", "scheduler", "rng", "step", "elapsed", "model_config", "train_config"):
        assert key in st
    assert set(st["rng"]) >= {"python", "numpy", "torch"}
    assert (tmp_path / "c" / "resume.pt").stat().st_size < 30 * 2**20
    # the export is a weights file the model package loads
    from ufm_coreg.model import load_weights

    m = load_weights(s["export"])
    assert m.weights_meta["stage"] == "stage1" and m.weights_meta["steps"] == 2


def test_resume_from_another_stage_refused(synth_root, tmp_path):
    import pytest

    from ufm_coreg.errors import ConfigError

    out = str(tmp_path / "s")
    tr = Trainer(make_cfg(synth_root, "stage1", run={"max_steps": 1, "out": out}), resume=False)
    tr.fit(export=False)
    sar = [{"kind": "images", "paths": ["sar.png"], "modality": "sar"}]
    with pytest.raises(ConfigError, match="belongs to stage1"):
        Trainer(make_cfg(synth_root, "stage2", sources=sar, run={"out": out}), resume=True)


def test_lr_schedule_and_auto_horizon(synth_root, tmp_path):
    from ufm_coreg.train.config import OptimSection
    from ufm_coreg.train.trainer import lr_lambda

    f = lr_lambda(OptimSection(warmup_steps=10, total_steps=110, min_lr_ratio=0.1))
    assert f(0) == 0.1 and f(9) == 1.0
    assert abs(f(60) - 0.55) < 1e-9 and abs(f(110) - 0.1) < 1e-9 and abs(f(500) - 0.1) < 1e-9
    h = {"v": None}
    g = lr_lambda(OptimSection(warmup_steps=0, total_steps="auto"), lambda: h["v"])
    assert g(50) == 1.0  # horizon unknown: constant
    h["v"] = 100
    assert abs(g(100) - 0.1) < 1e-9
    # with a time budget the horizon is fixed after warm-up from the measured rate, and kept on resume
    cfg = make_cfg(synth_root, "stage1", optim={"total_steps": "auto", "warmup_steps": 0},
                   run={"max_minutes": 10.0, "out": str(tmp_path / "h")})
    tr = Trainer(cfg, resume=False)
    for _ in range(20):
        tr.train_step()
    tr._step_times = [2.0] * 20
    tr.elapsed = 60.0  # 9 of the 10 minutes left at 2 s/step -> 270 more steps
    tr._maybe_fix_horizon()
    assert tr.horizon == 20 + 270
    tr.save_checkpoint()
    assert Trainer(cfg, resume=True).horizon == 290


@pytest.mark.slow
def test_sigterm_checkpoints_and_resume_continues(synth_root, tmp_path):
    """A real `kill` of a running `ufm-coreg train`: the checkpoint is written, the exit code is 130,
    and the same command continues from the step it reached."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import yaml

    from _ufm_train_helpers import TINY_OVERRIDES

    cfg = {
        "stage": 1, "model": {"preset": "tiny", "overrides": TINY_OVERRIDES},
        "data": {"root": str(synth_root), "crop": 64, "batch_size": 2,
                 "sources": [{"kind": "images", "paths": ["opt.png"], "modality": "optical"}]},
        "augment": {"min_matches": 4},
        "run": {"max_steps": 100000, "threads": 1, "log_every": 1, "checkpoint_every_steps": 0,
                "checkpoint_every_minutes": 0},
        "validation": {"sets": [], "at_start": False, "every_steps": 0},
    }
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ufm_coreg", "train", "--config", str(p), "--out", str(out), "--progress", "none"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "log.jsonl"
    t0 = time.time()
    while time.time() - t0 < 120 and (not log.exists() or log.read_text().count('"train"') < 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    st = load_resume(out / "resume.pt")
    assert st["step"] >= 3
    # the same command with a budget just above the step reached continues from there
    cmd2 = cmd + ["--max-steps", str(st["step"] + 2), "--json"]
    r = subprocess.run(cmd2, capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["step"] == st["step"] + 2
