"""``ufm-coreg demo OUTDIR``: make a synthetic misregistered pair, align it, report the error."""
from __future__ import annotations

import click

from .options import print_summary, progress_option, run_command, verbosity_options


@click.command("demo")
@click.argument("outdir", type=click.Path(file_okay=False, path_type=str))
@click.option("--size", type=click.IntRange(128, 20000), default=1024, show_default=True, help="Image side in pixels.")
@click.option("--json", "json_summary", is_flag=True, help="Print a JSON summary on stdout.")
@verbosity_options
@progress_option
def demo(outdir, size, json_summary, verbose, quiet, progress):
    """Synthesise a misregistered pair in OUTDIR, align it with the default settings and print the
    error at check points before and after.

    The data are SYNTHETIC (a terrain-like texture made by ufm-coreg, georeferenced in UTM 33N; the
    moving image is the same scene seen through a known shift + small rotation/scale and another
    radiometry), so the true error is known exactly. Real imagery is harder.
    """
    from pathlib import Path

    from ..errors import OutputError

    def body(reporter):
        from ..demo import run_demo

        p = Path(outdir)
        if p.exists() and not p.is_dir():
            raise OutputError(f"{p} exists and is not a folder; give a folder for the demo files")
        p.mkdir(parents=True, exist_ok=True)
        return run_demo(p, size=size, progress=reporter)

    def done(out):
        res = out["result"]
        b, a = out["before"], out["after"]
        summary = {**res.summary(), "synthetic": True, "reference": out["pair"]["reference"],
                   "moving": out["pair"]["moving"], "error_before": b, "error_after": a}
        human = "\n".join([
            "ufm-coreg demo (SYNTHETIC data made by ufm-coreg; the true warp is known exactly)",
            f"  reference: {out['pair']['reference']}",
            f"  moving:    {out['pair']['moving']}  (shift {out['pair']['shift_px']} px, rotation "
            f"{out['pair']['rotation_deg']} deg, scale {out['pair']['scale']}, other radiometry)",
            f"  aligned:   {res.output}  ({summary['transform']} from {summary['n_gcps']} GCPs)",
            f"  error at {b['n_points']} check points before: RMSE {b['rmse_px']:.3f} px, max {b['max_px']:.3f} px",
            f"  error at {a['n_points']} check points after:  RMSE {a['rmse_px']:.3f} px, max {a['max_px']:.3f} px",
        ])
        print_summary(summary, json_summary, quiet, human)

    run_command(body, progress=progress, verbose=verbose, quiet=quiet, json_summary=json_summary, on_success=done)
