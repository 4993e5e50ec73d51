"""Resume checkpoints: ONE file per stage, overwritten atomically (temp file + rename).

It holds the model (config + full state), the optimiser and LR-scheduler states, the RNG states of
python, numpy and torch (and CUDA), the step (which is also the data sampler's position: batches are a
function of (seed, step)), the accumulated wall time and a copy of the training config. Plain
tensors and builtins only, so it loads with ``torch.load(weights_only=True)``. Kept under 30 MB: the
optimiser state exists only for trainable tensors (the tiny model's whole file is ~15 MB).
"""
from __future__ import annotations

import logging
import os
import random
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger(__name__)

__all__ = ["capture_rng", "restore_rng", "save_resume", "load_resume", "MAX_RESUME_MB"]

MAX_RESUME_MB = 30.0


def capture_rng() -> dict:
    import torch

    st = np.random.get_state(legacy=False)
    out = {
        "python": random.getstate(),
        "numpy": {"bit_generator": st["bit_generator"], "key": torch.from_numpy(st["state"]["key"].astype(np.int64)),
                  "pos": int(st["state"]["pos"]), "has_gauss": int(st["has_gauss"]), "gauss": float(st["gauss"])},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def restore_rng(state: dict) -> None:
    import torch

    if "python" in state:
        v = state["python"]
        random.setstate((v[0], tuple(v[1]), v[2]))
    if "numpy" in state:
        n = state["numpy"]
        np.random.set_state({"bit_generator": n["bit_generator"],
                             "state": {"key": n["key"].numpy().astype(np.uint32), "pos": int(n["pos"])},
                             "has_gauss": int(n["has_gauss"]), "gauss": float(n["gauss"])})
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_resume(path: str | Path, state: dict) -> float:
    """Write ``state`` atomically to ``path``; returns the size in MB (warns above MAX_RESUME_MB)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=path.parent)
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    mb = path.stat().st_size / 2**20
    if mb > MAX_RESUME_MB:
        log.warning("resume checkpoint %s is %.1f MB (> %.0f MB)", path, mb, MAX_RESUME_MB)
    return mb


def load_resume(path: str | Path) -> dict:
    import pickle

    import torch

    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        raise InputError(f"resume checkpoint {path} is unreadable ({str(exc).splitlines()[0][:160]}); "
                         "delete it to start the stage afresh") from exc
