"""Regenerate the example figures in docs/img (run from the repository root):

    .venv/bin/python docs/img/make_figures.py [--data ../shared/data] [--work /tmp/ufm-coreg-figures]

Synthetic demo figures need nothing; the Sentinel-1/2 and MMA figures need the shared data folder
(Sen1Floods11 sample chip, SRIF) and are skipped without it. Uses the public API only.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import rasterio

import ufm_coreg
from ufm_coreg import viz

HERE = Path(__file__).resolve().parent


def misregister(src_path, dst_path, d, band=1):
    """One-band copy of ``src_path`` whose geotransform is moved by ``d`` pixels (content unchanged)."""
    with rasterio.open(src_path) as src:
        t = src.transform
        profile = src.profile
        profile.update(count=1, transform=rasterio.Affine(t.a, t.b, t.c + d[0] * t.a + d[1] * t.b,
                                                          t.d, t.e, t.f + d[0] * t.d + d[1] * t.e))
        with rasterio.open(dst_path, "w", **profile) as dst:
            dst.write(src.read(band), 1)
    return Path(dst_path)


def demo_figures(work: Path) -> None:
    demo = work / "demo"
    subprocess.run([sys.executable, "-m", "ufm_coreg", "demo", str(demo), "--size", "1024", "--progress", "none",
                    "-q"], check=True)
    ref, mov = demo / "reference.tif", demo / "moving.tif"
    res = ufm_coreg.coregister(mov, ref, output=work / "demo_aligned.tif", tile_size=256, overwrite=True)
    grid = viz.DisplayGrid.from_dict(res.report["work_grid"])
    viz.summary_figure(res, HERE / "summary-demo.png")
    viz.plot_overlay(ref, mov, res.output, mode=["checkerboard", "swipe"], n_checks=4,
                     window=(560, 420, 160, 160), path=HERE / "overlay-demo.png")
    viz.plot_residuals(res.gcps, res.transform, background=ref, grid=grid, path=HERE / "residuals-demo.png")
    viz.plot_tile_map(res.report, background=ref, grid=grid, path=HERE / "tiles-demo.png")


def s1s2_figures(data: Path, work: Path) -> None:
    floods = data / "s1s2" / "sen1floods11"
    s1, s2 = floods / "S1" / "Spain_7370579_S1Hand.tif", floods / "S2" / "Spain_7370579_S2Hand.tif"
    mov = misregister(s1, work / "s1_vv_misregistered.tif", np.array([2.4, -1.7]))
    res = ufm_coreg.coregister(mov, s2, output=work / "s1_aligned.tif", reference_band=8, moving_modality="sar",
                               reference_modality="optical", tile_size=256, overwrite=True)
    grid = viz.DisplayGrid.from_dict(res.report["work_grid"])
    viz.summary_figure(res, HERE / "summary-s1s2.png")
    viz.plot_matches(mov, s2, res.gcps, band1=8, grid=grid,
                     labels=("Sentinel-1 VV (moving)", "Sentinel-2 B8 (reference)"), path=HERE / "matches-s1s2.png")


def mma_figure(data: Path) -> None:
    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.eval.pairs import make_pair_set
    from ufm_coreg.eval.runner import evaluate

    pairs = make_pair_set("srif-product", root=data, limit=5,
                          categories=["Optical-SAR", "Optical-Infrared", "Optical-Optical"])
    results = evaluate({name: build_matcher(name) for name in ("classical", "sift", "orb")}, pairs)
    viz.plot_mma(results, title="MMA on SRIF validation pairs (srif-product, 5 per category)",
                 path=HERE / "mma-srif.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/ufm-coreg-figures"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    demo_figures(args.work)
    if (args.data / "s1s2" / "sen1floods11").is_dir():
        s1s2_figures(args.data, args.work)
    if (args.data / "srif").is_dir():
        mma_figure(args.data)
    for p in sorted(HERE.glob("*.png")):
        print(f"{p.name}: {p.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
