"""``ufm-coreg``: the command-line front end (a thin layer over :mod:`ufm_coreg.api`).

``ufm-coreg MOVING REFERENCE -o OUT`` runs the default ``coregister`` command; other commands are
loaded lazily so that ``ufm-coreg --help`` stays fast. Each command module exposes a click command;
shared options live in :mod:`ufm_coreg.cli.options`.
"""
from __future__ import annotations

import importlib
import sys

import click

#: command name -> (module, attribute); modules are imported only when the command runs
COMMANDS = {
    "coregister": ("ufm_coreg.cli.coregister", "coregister"),
    "apply": ("ufm_coreg.cli.apply", "apply"),
    "demo": ("ufm_coreg.cli.demo", "demo"),
    "train": ("ufm_coreg.cli.train", "train"),
    "finetune": ("ufm_coreg.cli.train", "finetune"),
    "evaluate": ("ufm_coreg.cli.evaluate", "evaluate"),
    "weights": ("ufm_coreg.cli.weights", "weights"),
    "batch": ("ufm_coreg.cli.batch", "batch"),
}
DEFAULT_COMMAND = "coregister"


class DefaultLazyGroup(click.Group):
    """A group whose commands load on demand and whose first positional argument, when it is not a
    command name, is handed to the default command (``ufm-coreg a.tif b.tif -o c.tif``)."""

    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr = COMMANDS[name]
        return getattr(importlib.import_module(module), attr)

    def parse_args(self, ctx, args):
        # a first word that is not a command (nor the group's own --help/--version) starts the default
        # command, so 'ufm-coreg -overwrite a.tif b.tif -o c.tif' reaches coregister's own options too
        if args and args[0] not in COMMANDS and args[0] not in ("-h", "--help", "--version"):
            args = [DEFAULT_COMMAND, *args]
        return super().parse_args(ctx, args)


@click.group(cls=DefaultLazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="ufm-coreg", prog_name="ufm-coreg")
def cli():
    """Co-register a MOVING raster onto a REFERENCE raster (SAR, optical, NIR, SWIR, ...).

    \b
    ufm-coreg moving.tif reference.tif -o aligned.tif     # same as 'ufm-coreg coregister ...'
    ufm-coreg demo OUTDIR                                # built-in synthetic demo
    ufm-coreg COMMAND --help                             # help for one command
    """


def main(argv=None):
    try:
        return cli.main(args=argv, prog_name="ufm-coreg", standalone_mode=True)
    except KeyboardInterrupt:  # pragma: no cover - click converts most of these itself
        click.echo("ufm-coreg: interrupted; no output was written", err=True)
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
