"""The engine against georeferencing that is off by more than its tiles search (the coarse search).

Real georeferenced pairs of one grid from ``../shared/data`` (the Sen1Floods11 chip: S1 VV → S2 red;
the Landsat-8 subset: NIR B5 → red B4 and thermal B10 → red B4). The moving raster is written with
its geotransform moved by ``k`` pixels (the direction turns with each case, so both signs of both
axes occur), which is a pure georeferencing error: the true correction is ``T(p) = p + d`` in
work pixels, ``d`` known (the Landsat-8 quality band, whose clouds are masked on both sides, is moved with the
moving raster). ``ufm_coreg.coregister`` then runs with default settings (the matcher
``auto`` picks), once with the coarse search (``coarse_search="auto"``, the default) and once without
(``"off"``). Printed per case and offset: the verdict, the coarse search's finding, and the error of
the fitted transform at a 7 × 7 lattice of check points inside 10 % of the borders (RMSE of
``T̂(q) − q − d``, px); a refused run has no error. The pairs' own co-registration (≤ 1 px by the
products' provenance) is part of the truth: the offset 0 row shows it.

    python benchmarks/bench_coarse_search.py [--offsets 0 10 25 50 100] [--cases s1-s2red l8-nir-red]
        [--json OUT] [--markdown OUT]

Not a timed test; the seconds column is what this machine took.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
L8 = "landsat8_sentinel2/landsat8/small_full_data_cloudy"
S1S2 = "s1s2/sen1floods11"
#: the Landsat-8 subset's quality band (pre-collection layout, LPGS 2.5.1): its clouds are masked on
#: both sides, as in the scene benchmark (the cloud field's parallax between bands is not the ground's)
L8_QA = (f"{L8}/l8_BQA.tif", "landsat-bqa-pre")
QA = {"l8-nir-red": L8_QA, "l8-thermal-red": L8_QA}
#: engine options of a case (the scene benchmark's: the clouded Landsat tiles keep 30 % valid pixels)
ENGINE = {"l8-nir-red": {"min_valid": 0.3}, "l8-thermal-red": {"min_valid": 0.3}}
#: case -> (moving path, band, modality), (reference path, band, modality)
CASES = {
    "s1-s2red": ((f"{S1S2}/S1/Spain_7370579_S1Hand.tif", 1, "sar"), (f"{S1S2}/S2/Spain_7370579_S2Hand.tif", 4, "optical")),
    "l8-nir-red": ((f"{L8}/l8_B5.tif", 1, "nir"), (f"{L8}/l8_B4.tif", 1, "optical")),
    "l8-thermal-red": ((f"{L8}/l8_B10.tif", 1, "thermal"), (f"{L8}/l8_B4.tif", 1, "optical")),
}
OFFSETS = (0.0, 10.0, 25.0, 50.0, 100.0)


def direction(i: int) -> np.ndarray:
    """Unit direction of case ``i``'s offsets: 37° + 90° i (every quadrant over four cases)."""
    a = math.radians(37.0 + 90.0 * i)
    return np.array([math.cos(a), math.sin(a)])


def write_band(src_path: Path, band: int, out: Path, move_px=(0.0, 0.0)) -> None:
    """``band`` of ``src_path`` as a one-band GeoTIFF at ``out``, its geotransform moved so that its
    pixel q is claimed where its pixel q - move_px truly is: on a grid the reference shares, the
    content at reference pixel p then lies at work pixel p - move_px (T(p) = p - move_px)."""
    import rasterio
    from rasterio.transform import Affine

    with rasterio.open(src_path) as s:
        data, prof = s.read(band), s.profile.copy()
    prof.update(count=1, driver="GTiff", transform=prof["transform"] @ Affine.translation(-move_px[0], -move_px[1]))
    prof.pop("blockxsize", None), prof.pop("blockysize", None), prof.pop("tiled", None)
    with rasterio.open(out, "w", **prof) as d:
        d.write(data, 1)


def check_error(T, d: np.ndarray, width: int, height: int, n: int = 7) -> float:
    """RMSE (px) of ``T(q) - q - d`` on an n × n lattice inside 10 % of the borders."""
    xs = np.linspace(0.1 * (width - 1), 0.9 * (width - 1), n)
    ys = np.linspace(0.1 * (height - 1), 0.9 * (height - 1), n)
    q = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    e = T(q) - q - d
    return float(np.sqrt((e ** 2).sum(1).mean()))


def run_case(name: str, i: int, k: float, tmp: Path, data: Path, mode: str) -> dict:
    from ufm_coreg.api import coregister
    from ufm_coreg.errors import UfmError

    (mp, mb, mm), (rp, rb, rm) = CASES[name]
    move = k * direction(i)
    ref = tmp / f"{name}_ref.tif"
    if not ref.exists():
        write_band(data / rp, rb, ref)
    mov = tmp / f"{name}_mov_{k:g}.tif"
    if not mov.exists():
        write_band(data / mp, mb, mov, move)
    opts = dict(ENGINE.get(name, {}))
    if name in QA:
        qa_path, qa_type = QA[name]
        mqa = tmp / f"{name}_mov_qa_{k:g}.tif"
        if not mqa.exists():
            write_band(data / qa_path, 1, mqa, move)
        opts.update(moving_qa=str(mqa), moving_qa_type=qa_type, reference_qa=str(data / qa_path),
                    reference_qa_type=qa_type)
    d = -move  # T(p) = p + d: the content at reference p sits at moving work pixel p - move
    row = {"case": name, "offset_px": k, "true_d": [round(float(v), 2) for v in d], "coarse_search": mode}
    t0 = time.perf_counter()
    try:
        res = coregister(mov, ref, output=None, moving_modality=mm, reference_modality=rm, coarse_search=mode,
                         **opts)
        report, T, status = res.report, res.transform, res.status
    except UfmError as exc:
        res = getattr(exc, "result", None)
        report, T, status = (res.report if res is not None else {}), None, "refused"
    row["seconds"] = round(time.perf_counter() - t0, 2)
    row["status"] = status
    cs = (report or {}).get("coarse_search") or {}
    row["coarse"] = {k2: cs.get(k2) for k2 in ("applied", "offset", "estimate_px", "confident", "reason", "n_matches",
                                               "n_agreeing", "seconds")}
    grid = (report or {}).get("work_grid") or {}
    row["check_rmse_px"] = (check_error(T, d, grid["width"], grid["height"]) if T is not None and grid else None)
    row["matcher"] = ((report or {}).get("matcher") or {}).get("name")
    return row


def markdown(rows: list[dict]) -> str:
    lines = ["| case | offset px | coarse search | verdict | coarse offset applied | check RMSE px | s |",
             "|---|---:|---|---|---|---:|---:|"]
    for r in rows:
        c = r["coarse"]
        applied = str(c["offset"]) if c.get("applied") else "–"
        err = "–" if r["check_rmse_px"] is None else f"{r['check_rmse_px']:.3f}"
        lines.append(f"| {r['case']} | {r['offset_px']:g} | {r['coarse_search']} | {r['status']} | {applied} | {err} | "
                     f"{r['seconds']:.1f} |")
    ok = {m: sum(1 for r in rows if r["coarse_search"] == m and r["status"] != "refused") for m in ("auto", "off")}
    n = {m: sum(1 for r in rows if r["coarse_search"] == m) for m in ("auto", "off")}
    lines.append("")
    lines.append(f"aligned: {ok['auto']} of {n['auto']} with the coarse search, {ok['off']} of {n['off']} without")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--offsets", type=float, nargs="+", default=list(OFFSETS))
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--modes", nargs="+", default=["auto", "off"], choices=["auto", "off"])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)
    missing = [c for c in args.cases for p in (CASES[c][0][0], CASES[c][1][0]) if not (args.data / p).exists()]
    if missing:
        print(f"bench_coarse_search: {args.data} lacks the rasters of {sorted(set(missing))}; "
              "run it where ../shared/data exists", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-coarse-") as tmp:
        for name in args.cases:
            for k in args.offsets:
                for mode in args.modes:
                    row = run_case(name, list(CASES).index(name), k, Path(tmp), args.data, mode)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    md = markdown(rows)
    print(md)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.markdown:
        args.markdown.write_text(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
