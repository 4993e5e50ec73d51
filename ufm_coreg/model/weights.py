"""The weights contract: one safe file per model, registered names with SHA-256.

File content (``torch.save`` of plain tensors and builtins only)::

    {"format_version": 1, "config": UFMConfig.to_dict(), "modalities": [...], "pairs": [...],
     "normalisation": {modality: {"low_pct", "high_pct", "log_if_linear"}}, "state_dict": {...},
     "meta": {...JSON-serialisable...}}

Loading uses ``torch.load(weights_only=True)`` (no arbitrary unpickling) and ``strict=True``.
Registered names live in ``ufm_coreg/weights/registry.json``: ``{"default": null | {"file": ...,
"sha256": ..., ...}, ...}``; files are relative to that folder. ``default`` is ``null`` until trained
weights are shipped, and loading it is then an error (never random weights).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

from ..errors import ConfigError, WeightsError
from ..modalities import get_modality

__all__ = [
    "FORMAT_VERSION",
    "WEIGHTS_DIR",
    "REGISTRY_PATH",
    "save_weights",
    "load_weights",
    "read_weights_file",
    "sha256_file",
    "load_registry",
    "resolve_weights",
    "default_weights_available",
]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
REGISTRY_PATH = WEIGHTS_DIR / "registry.json"
_KEYS = ("format_version", "config", "modalities", "pairs", "normalisation", "state_dict", "meta")


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _normalisation(modalities) -> dict:
    out = {}
    for m in modalities:
        mod = get_modality(m)
        out[m] = {"low_pct": float(mod.low_pct), "high_pct": float(mod.high_pct), "log_if_linear": bool(mod.log_if_linear)}
    return out


def save_weights(path, model, meta: dict | None = None) -> str:
    """Write ``model`` (a :class:`~ufm_coreg.model.UFM`) to ``path`` atomically; returns its SHA-256.

    ``meta`` must be JSON-serialisable (training data, steps, metrics...)."""
    import torch

    meta = dict(meta or {})
    try:
        meta = json.loads(json.dumps(meta))
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"weights meta must be JSON-serialisable ({exc}); pass plain numbers/strings") from exc
    cfg = model.cfg
    payload = {
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "modalities": list(cfg.modalities),
        "pairs": list(cfg.pairs),
        "normalisation": _normalisation(cfg.modalities),
        "state_dict": {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()},
        "meta": meta,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _replace_atomically(path, lambda tmp: torch.save(payload, tmp))
    return sha256_file(path)


def _replace_atomically(path: Path, write_fn) -> None:
    """``write_fn(tmp)`` for a temporary file next to ``path``, then rename it over ``path`` (an
    error leaves ``path`` as it was and no temporary file)."""
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write_fn(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_registry() -> dict:
    """The registered weight names (``registry.json``); missing file -> ``{"default": None}``."""
    if not REGISTRY_PATH.exists():
        return {"default": None}
    try:
        data = json.loads(REGISTRY_PATH.read_text())
    except ValueError as exc:
        raise WeightsError(f"{REGISTRY_PATH} is not valid JSON ({exc}); fix or restore the file") from exc
    if not isinstance(data, dict):
        raise WeightsError(f"{REGISTRY_PATH} must hold a JSON object name -> entry; restore the file")
    return data


def register_weights(path, name: str = "default", max_mb: float = 15.0) -> dict:
    """Register the weights file ``path`` as ``name`` in the package's ``registry.json`` (a maintainer
    step before a release: the file must lie in the package's weights folder, load cleanly and be at
    most ``max_mb``). Writes the entry {file, sha256, preset, size_mb, stage, steps, train_minutes,
    init} (from the file's training meta; None where it has none) atomically and returns it."""
    path = Path(path).resolve()
    if path.parent != WEIGHTS_DIR.resolve():
        raise WeightsError(f"{path} is not in the package's weights folder {WEIGHTS_DIR}; copy it there first "
                           f"(only files inside the package ship with it)")
    size_mb = path.stat().st_size / 1e6
    if size_mb > max_mb:
        raise WeightsError(f"{path.name} is {size_mb:.1f} MB, over the {max_mb:g} MB a shipped file may have; "
                           f"use a smaller preset")
    payload = read_weights_file(path)
    meta = payload.get("meta") or {}
    entry = {
        "file": path.name, "sha256": sha256_file(path), "preset": meta.get("config", {}).get("model", {}).get("preset"),
        "size_mb": round(size_mb, 2), "stage": meta.get("stage"), "steps": meta.get("steps"),
        "train_minutes": meta.get("train_minutes"), "init": meta.get("init"),
    }
    registry = load_registry()
    registry[str(name)] = entry
    _replace_atomically(REGISTRY_PATH, lambda tmp: Path(tmp).write_text(json.dumps(registry, indent=2) + "\n"))
    return entry


def default_weights_available() -> bool:
    """True when ``default`` is registered and its file is present (no hashing, no torch)."""
    entry = load_registry().get("default")
    return isinstance(entry, dict) and (WEIGHTS_DIR / str(entry.get("file", ""))).is_file()


def resolve_weights(name_or_path="default", sha256: str | None = None) -> tuple[Path, str | None]:
    """A registered name or a file path -> (file path, expected SHA-256 or None)."""
    text = str(name_or_path)
    registry = load_registry()
    p = Path(text).expanduser()
    if text not in registry and p.is_file():
        return p, sha256
    if text in registry:
        entry = registry[text]
        if entry is None:
            raise WeightsError(
                f"no trained UFM weights are shipped yet for {text!r}; train some with `ufm-coreg train` "
                f"or pass --weights PATH (or use --matcher classical)"
            )
        if not isinstance(entry, dict) or "file" not in entry or "sha256" not in entry:
            raise WeightsError(f"registry entry {text!r} in {REGISTRY_PATH} needs 'file' and 'sha256'; fix the registry")
        path = WEIGHTS_DIR / entry["file"]
        if not path.is_file():
            raise WeightsError(f"registered weights {text!r} point to missing file {path}; reinstall ufm-coreg or pass --weights PATH")
        if sha256 is not None and sha256.lower() != str(entry["sha256"]).lower():
            raise WeightsError(f"the SHA-256 given for {text!r} disagrees with the registry; pass the registered hash or none")
        return path, str(entry["sha256"])
    raise WeightsError(
        f"weights {text!r} are neither a file nor a registered name (registered: "
        f"{', '.join(registry) or 'none'}); pass an existing weights file"
    )


def read_weights_file(path, sha256: str | None = None) -> dict:
    """Check the hash (when given), load safely and validate the payload; returns it."""
    import torch

    path = Path(path)
    if sha256 is not None:
        got = sha256_file(path)
        if got.lower() != sha256.lower():
            raise WeightsError(
                f"weights file {path} has SHA-256 {got}, expected {sha256}; the file is corrupt or not the "
                f"registered one: re-download/reinstall it or pass the right hash"
            )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - anything torch.load raises means: not a usable file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise WeightsError(
            f"{path} is not a safe ufm-coreg weights file ({first[:200]}); use a file written by save_weights"
        ) from exc
    if not isinstance(payload, dict) or any(k not in payload for k in _KEYS):
        raise WeightsError(f"{path} lacks the ufm-coreg weights keys {list(_KEYS)}; use a file written by save_weights")
    if not isinstance(payload["format_version"], int) or payload["format_version"] > FORMAT_VERSION:
        raise WeightsError(
            f"{path} has weights format {payload['format_version']!r}, this ufm-coreg reads up to "
            f"{FORMAT_VERSION}; upgrade ufm-coreg"
        )
    return payload


def load_weights(name_or_path="default", sha256: str | None = None, device="cpu"):
    """A registered name or a file -> an evaluated :class:`~ufm_coreg.model.UFM` on ``device``
    ("cpu", "cuda", or "auto"). Raises :class:`~ufm_coreg.errors.WeightsError` for a missing or
    unregistered name, ``default`` without shipped weights, a hash mismatch, an unsafe or foreign
    file, or tensors that do not fit the stored config."""
    import torch

    from .config import UFMConfig
    from .network import UFM

    path, expected = resolve_weights(name_or_path, sha256)
    payload = read_weights_file(path, expected)
    try:
        cfg = UFMConfig.from_dict(payload["config"])
    except (ConfigError, TypeError) as exc:
        raise WeightsError(f"{path}: its model config is not understood ({exc}); upgrade ufm-coreg") from exc
    if list(cfg.modalities) != list(payload["modalities"]) or list(cfg.pairs) != list(payload["pairs"]):
        raise WeightsError(f"{path}: modalities/pairs disagree with its config; the file is corrupt")
    cur = _normalisation(cfg.modalities)
    if payload["normalisation"] != cur:
        log.warning("%s was trained with another per-modality normalisation (%s) than this version uses", path,
                    payload["normalisation"])
    model = UFM(cfg)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        raise WeightsError(
            f"{path}: its tensors do not fit the model its config describes ({str(exc).splitlines()[0][:200]}); "
            f"the file is corrupt or from an incompatible version"
        ) from exc
    if device in (None, "auto"):
        device = "cuda" if torch.cuda.is_available() else "cpu"
    model.weights_meta = dict(payload["meta"])
    model.weights_path = str(path)
    return model.to(device).eval()
