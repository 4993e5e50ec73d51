"""``ufm-coreg evaluate``: score matchers on the evaluation pair sets (MMA, homography AUC, RMSE, FPS)."""
from __future__ import annotations

import logging
import sys

import click
import numpy as np

from ..errors import UfmError
from ..eval.matchers import EXTRA_MATCHER_NAMES, MATCHER_NAMES
from ..eval.pairs import EXTRA_SETS, PAIR_SETS


@click.command("evaluate")
@click.option("--set", "set_name", type=click.Choice([*PAIR_SETS, *EXTRA_SETS, "all"]),
              default="srif-product", show_default=True,
              help="Evaluation pair set (same-grid-published: the same-grid crops rotated 1-90° as SRIF's "
              "published pairs, exact truth; all: the other three).")
@click.option("--matchers", default=",".join(MATCHER_NAMES), show_default=True,
              help=f"Comma-separated matcher names ({', '.join(MATCHER_NAMES)}; also "
              f"{', '.join(EXTRA_MATCHER_NAMES)}: UFM without guided re-matching).")
@click.option("--weights", default=None, help="UFM weights name or path (default: the shipped default weights).")
@click.option("--device", default="auto", show_default=True, help="auto|cpu|cuda for UFM.")
@click.option("--ufm-max-side", type=click.IntRange(min=0), default=None,
              help="Downscale images for the UFM network to this longer side (default: the matcher's, "
              "384; 0: full size). Guided re-matching stays at full size.")
@click.option("--ufm-option", "ufm_options", multiple=True, metavar="KEY=VAL",
              help="Option of the UFM matcher (repeatable), e.g. --ufm-option guided_step=16 or "
              "--ufm-option guided=false; applies to ufm and ufm-net.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for results.json, results.md and mma_*.png.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="At most N pairs per category.")
@click.option("--categories", default=None,
              help="Comma-separated SRIF categories to keep (e.g. Optical-SAR); default: all.")
@click.option("--rotation-search", is_flag=True, help="Also match image1 rotated in steps of --rotation-step and keep "
              "the rotation whose fit has the most inliers.")
@click.option("--rotation-step", type=click.FloatRange(min=1.0, max=180.0), default=90.0, show_default=True,
              help="Angle step of the rotation search (degrees): 90 tries 0/90/180/270, 30 tries 12 angles.")
@click.option("--fit", "fit_model", type=click.Choice(["homography", "affine", "similarity", "auto"]),
              default="homography", show_default=True,
              help="Model fitted to the matches for the corner error: homography (the protocol of the tables), "
              "the truth's own affine/similarity, or auto: similarity, affine or homography as the inliers "
              "choose by GRIC (diagnostics).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the synthetic warps.")
@click.option("--data", "data_root", default=None, type=click.Path(file_okay=False, exists=True),
              help="Shared data folder (default: UFM_COREG_DATA or ../shared/data).")
@click.option("--no-plots", is_flag=True, help="Skip the MMA-curve PNGs.")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def evaluate(set_name, matchers, weights, device, ufm_max_side, ufm_options, out_dir, limit, categories, rotation_search, rotation_step, fit_model,
             seed, data_root, no_plots, verbose):
    """Evaluate matchers on pairs with known ground truth and write results.json, results.md and
    MMA-curve plots into OUT; the markdown table is printed.

    \b
    ufm-coreg evaluate --set srif-product --matchers classical,sift --out eval_out --limit 5
    """
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s")
    from ..datasets import data_root as find_root
    from ..eval.matchers import build_matcher
    from ..eval.pairs import make_pair_set
    from ..eval.report import write_results
    from ..eval.runner import evaluate as run_evaluation

    from .options import parse_matcher_options

    try:
        ufm_opts = parse_matcher_options(ufm_options, "--ufm-option")
        if ufm_opts:
            from ..matching.registry import check_matcher_options

            check_matcher_options("ufm", ufm_opts)
        root = data_root or find_root()
        if root is None:
            raise UfmError("shared data folder not found; pass --data DIR or set UFM_COREG_DATA")
        names = [n.strip().lower() for n in matchers.split(",") if n.strip()]
        if not names:
            raise UfmError("no matcher named; pass --matchers, e.g. --matchers classical,sift")
        built = {}
        for name in names:
            try:
                built[name] = build_matcher(name, weights=weights, device=device, ufm_max_side=ufm_max_side,
                                            ufm_options=ufm_opts)
            except (UfmError, ImportError, OSError) as exc:
                if not name.startswith("ufm"):
                    raise
                click.echo(f"skipping {name}: {exc}", err=True)
        if not built:
            others = ", ".join(n for n in MATCHER_NAMES if n != "ufm")
            raise UfmError(f"no matcher could be built; name at least one of {others}")
        cats = [c.strip() for c in categories.split(",") if c.strip()] if categories else None
        specs = make_pair_set(set_name, root=root, limit=limit, seed=seed, categories=cats)
        if not specs:
            raise UfmError(f"no evaluation pairs found for --set {set_name} under {root}"
                           + (f" in categories {cats}" if cats else "") + "; check --data and --categories")
        click.echo(f"evaluating {', '.join(built)} on {len(specs)} pairs ({set_name})", err=True)
        angles = tuple(float(a) for a in np.arange(0.0, 360.0 - 1e-6, rotation_step))
        results = run_evaluation(built, specs, rotation_search=rotation_search, rotation_angles=angles,
                                 fit_model=fit_model)
        results["config"].update({"set": set_name, "limit": limit, "seed": seed,
                                  "categories": cats, "ufm_max_side": ufm_max_side,
                                  "ufm_options": ufm_opts,
                                  "command": _command_line(set_name, names, weights, limit, rotation_search, seed, cats,
                                                          rotation_step, fit_model, ufm_max_side, ufm_options)})
        written = write_results(results, out_dir, plots=not no_plots)
    except UfmError as exc:
        click.echo(f"ufm-coreg: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    click.echo(written["markdown"].read_text())
    click.echo("wrote " + ", ".join(str(p) for p in written.values()), err=True)


def _command_line(set_name, names, weights, limit, rotation_search, seed, categories=None, rotation_step=90.0,
                  fit_model="homography", ufm_max_side=None, ufm_options=()) -> str:
    parts = ["ufm-coreg evaluate", f"--set {set_name}", f"--matchers {','.join(names)}"]
    if ufm_max_side is not None:
        parts.append(f"--ufm-max-side {ufm_max_side}")
    parts.extend(f"--ufm-option {o}" for o in ufm_options)
    if categories:
        parts.append(f"--categories {','.join(categories)}")
    if weights:
        parts.append(f"--weights {weights}")
    if limit:
        parts.append(f"--limit {limit}")
    if rotation_search:
        parts.append("--rotation-search" + (f" --rotation-step {rotation_step:g}" if rotation_step != 90.0 else ""))
    if fit_model != "homography":
        parts.append(f"--fit {fit_model}")
    if seed:
        parts.append(f"--seed {seed}")
    return " ".join(parts) + " --out OUT"
