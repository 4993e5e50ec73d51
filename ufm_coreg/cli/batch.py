"""``ufm-coreg batch REFERENCE MOVING... -d OUTDIR``: align many rasters onto one reference.

Each MOVING is co-registered on its own (``OUTDIR/<stem>_aligned.tif`` + its report); a failure is
recorded and the batch goes on. Exit code: 0 when every raster was aligned, 1 when at least one
failed, 2 for bad usage, 130 when interrupted (the raster being written is removed; finished ones stay).
"""
from __future__ import annotations

import json
from pathlib import Path

import click

from .options import progress_option, run_command, verbosity_options


@click.command("batch")
@click.argument("reference", type=click.Path(path_type=str))
@click.argument("moving", nargs=-1, required=True, type=click.Path(path_type=str))
@click.option("-d", "--outdir", required=True, type=click.Path(file_okay=False, path_type=str),
              help="Folder for the aligned rasters and their reports.")
@click.option("--matcher", type=click.Choice(["auto", "ufm", "classical", "sift", "orb", "akaze"]), default=None)
@click.option("--transform", type=click.Choice(["auto", "shift", "affine", "poly2", "poly3", "tps"]), default=None)
@click.option("--fallback", type=click.Choice(["none", "shift"]), default=None)
@click.option("--overwrite", is_flag=True, default=None, help="Replace existing outputs.")
@click.option("--json", "json_summary", is_flag=True, help="Print a JSON list of per-file summaries on stdout.")
@verbosity_options
@progress_option
def batch(reference, moving, outdir, matcher, transform, fallback, overwrite, json_summary, verbose, quiet, progress):
    """Co-register every MOVING raster onto REFERENCE, writing into OUTDIR."""
    from ..errors import UfmError
    from ..progress import Stage

    overrides = dict(matcher=matcher, transform=transform, fallback=fallback, overwrite=overwrite)

    def body(reporter):
        from ..api import coregister
        from ..errors import OutputError

        out = Path(outdir)
        if out.exists() and not out.is_dir():
            raise OutputError(f"{out} exists and is not a folder; give a folder with -d")
        out.mkdir(parents=True, exist_ok=True)
        rows = []
        for i, m in enumerate(moving):
            stage = Stage(reporter, i / len(moving), (i + 1) / len(moving))
            target = out / f"{Path(m).stem}_aligned.tif"
            try:
                res = coregister(m, reference, output=target, progress=stage, **overrides)
                rows.append({"moving": m, **res.summary()})
            except UfmError as exc:
                if exc.exit_code == 130:
                    raise
                rows.append({"moving": m, "status": "failed", "output": None, "error": str(exc).splitlines()[0],
                             "exit_code": exc.exit_code})
                reporter.warning(f"{m}: {str(exc).splitlines()[0]}")
        return rows

    def done(rows):
        if json_summary:
            from ..geo.report import to_jsonable

            click.echo(json.dumps(to_jsonable(rows)))
        elif not quiet:
            for r in rows:
                if r["status"] == "aligned":
                    click.echo(f"aligned  {r['moving']} -> {r['output']} ({r['transform']}, RMSE "
                               f"{r['rmse_px']:.3f} px)")
                else:
                    click.echo(f"FAILED   {r['moving']}: {r['error']}")
        n_bad = sum(r["status"] != "aligned" for r in rows)
        if n_bad:
            click.echo(f"ufm-coreg: error: {n_bad} of {len(rows)} rasters could not be aligned", err=True)
            raise SystemExit(1)

    run_command(body, progress=progress, verbose=verbose, quiet=quiet, json_summary=json_summary, on_success=done)
