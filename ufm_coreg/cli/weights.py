"""``ufm-coreg weights``: list the registered UFM weights, hash a weights file, register one (maintainers)."""
from __future__ import annotations

import sys

import click

__all__ = ["weights"]


@click.group("weights")
def weights():
    """Registered UFM model weights (names usable with --weights) and their hashes."""


@weights.command("list")
def list_weights():
    """List registered weight names, their files, SHA-256 and whether the file is installed."""
    from ..model.weights import WEIGHTS_DIR, load_registry

    for name, entry in load_registry().items():
        if entry is None:
            click.echo(f"{name}\t(none shipped yet: train with `ufm-coreg train` or pass --weights PATH)")
            continue
        path = WEIGHTS_DIR / str(entry.get("file", ""))
        state = "installed" if path.is_file() else "MISSING"
        click.echo(f"{name}\t{entry.get('file')}\tsha256={entry.get('sha256')}\t{state}")


@weights.command("hash")
@click.argument("path", type=click.Path(exists=True, dir_okay=False))
def hash_weights(path):
    """Print the SHA-256 of PATH (what registry.json records), and its model summary when PATH is a
    valid ufm-coreg weights file."""
    from ..errors import WeightsError
    from ..model.weights import read_weights_file, sha256_file

    digest = sha256_file(path)
    click.echo(f"{digest}  {path}")
    try:
        payload = read_weights_file(path)
    except WeightsError as exc:
        click.echo(f"ufm-coreg: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    cfg = payload["config"]
    click.echo(
        f"format {payload['format_version']}; layers {cfg.get('n_layers')} (pair layers {cfg.get('n_pair_layers')}), "
        f"hidden {cfg.get('d_model')}; modalities {', '.join(payload['modalities'])}; {len(payload['pairs'])} pairs"
    )


@weights.command("register")
@click.argument("path", type=click.Path(exists=True, dir_okay=False))
@click.option("--name", default="default", show_default=True, help="Registered name (default: the shipped default).")
def register(path, name):
    """Register PATH (a weights file inside the package's weights folder) under NAME in the package's
    registry.json with its SHA-256 -- the release step that makes it the offline default."""
    from ..errors import WeightsError
    from ..model.weights import REGISTRY_PATH, register_weights

    try:
        entry = register_weights(path, name)
    except WeightsError as exc:
        click.echo(f"ufm-coreg: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    click.echo(f"registered {name!r} -> {entry['file']} sha256={entry['sha256']} ({entry['size_mb']} MB) in {REGISTRY_PATH}")
