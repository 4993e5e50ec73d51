"""Speed and scale: end-to-end time, tiles/s and peak RSS of ``coregister`` against scene size, and the
ratio to a plain reprojection of the same scene, all measured in one run.

For each size (default 1,000², 2,500², 5,000², 10,000² pixels) a synthetic pair is written block by
block (uint16, the project's terrain-like texture with a known shift + rotation + scale, see
``ufm_coreg.demo``). Then, each in a fresh child process that reports its wall time and peak resident
memory (``resource.getrusage``):

- ``engine:<matcher>``: ``coregister(moving, reference, output=COG)`` with default settings (tile
  size 512, at most 64 tiles, cubic resampling, COG on the reference grid); tiles/s is the number of
  matched tiles over the end-to-end time and over the matching stage alone; check RMSE is the error
  at a 7×7 lattice of check points (``ufm_coreg.demo.check_point_errors``);
- ``rasterio``: the moving raster through a ``WarpedVRT`` onto the reference grid (same CRS, pixel
  size and extent, cubic) copied to a COG with the engine's creation options (DEFLATE, 512 blocks);
- ``gdalwarp``: the same with the ``gdalwarp`` command, when it is on PATH.

The ratio column is a row's time over the rasterio reprojection's time for the same size. Numbers
depend on the machine and on whatever else runs on it: the load average is printed.

    python benchmarks/bench_speed.py [--sizes 1000 2500 5000 10000] [--matchers classical[,ufm]]
                                     [--device cpu|cuda] [--json OUT.json] [--markdown OUT.md] [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENGINE_CHILD = r"""
import json, resource, sys, time
args = json.loads(sys.argv[1])
t_imp = time.perf_counter()
from ufm_coreg.api import coregister
from ufm_coreg.demo import DemoPair, check_point_errors
import numpy as np
kw = dict(matcher=args["matcher"], overwrite=True)
if args.get("device"):
    kw["device"] = args["device"]
t0 = time.perf_counter()
res = coregister(args["moving"], args["reference"], output=args["output"], **kw)
wall = time.perf_counter() - t0
pair = DemoPair(args["reference"], args["moving"], np.array(args["S"]), {"size": args["size"]})
err = check_point_errors(pair, res.transform)
print(json.dumps({"wall_s": wall, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "timings": res.report["timings"], "tiles": res.report["tiles"]["n_selected"],
                  "n_gcps": len(res.gcps), "model": res.transform.kind, "check_rmse_px": err["rmse_px"],
                  "verdict": res.report["verdict"]["status"]}))
"""

RASTERIO_CHILD = r"""
import json, resource, sys, time
args = json.loads(sys.argv[1])
import rasterio
from rasterio.enums import Resampling
from rasterio.shutil import copy as rio_copy
from rasterio.vrt import WarpedVRT
t0 = time.perf_counter()
with rasterio.Env(GDAL_CACHEMAX=64):
    with rasterio.open(args["reference"]) as ref, rasterio.open(args["moving"]) as src:
        with WarpedVRT(src, crs=ref.crs, transform=ref.transform, width=ref.width, height=ref.height,
                       resampling=Resampling.cubic) as vrt:
            rio_copy(vrt, args["output"], driver="COG", COMPRESS="DEFLATE", BLOCKSIZE="512", BIGTIFF="IF_SAFER")
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def _child(code: str, payload: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", code, json.dumps(payload)], capture_output=True, text=True)
    if p.returncode:
        tail = (p.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {p.returncode}: {tail}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _gdalwarp(ref: Path, mov: Path, out: Path) -> dict:
    exe = shutil.which("gdalwarp")
    if exe is None:
        return {"error": "gdalwarp is not on PATH"}
    import rasterio

    with rasterio.open(ref) as r:
        b, crs, (w, h) = r.bounds, r.crs.to_string(), (r.width, r.height)
    cmd = ["/usr/bin/time", "-f", "%M", exe, "-q", "-overwrite", "-t_srs", crs, "-te", *map(str, b), "-ts", str(w), str(h),
           "-r", "cubic", "-of", "COG", "-co", "COMPRESS=DEFLATE", "-co", "BLOCKSIZE=512", "-co", "BIGTIFF=IF_SAFER",
           "--config", "GDAL_CACHEMAX", "64", str(mov), str(out)]
    if not Path("/usr/bin/time").is_file():
        cmd = cmd[3:]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        return {"error": f"gdalwarp exit {p.returncode}: {(p.stderr.strip().splitlines() or ['?'])[-1]}"}
    rss = None
    try:
        rss = int(p.stderr.strip().splitlines()[-1]) / 1024.0
    except (ValueError, IndexError):
        pass
    return {"wall_s": wall, "peak_rss_mb": rss}


def default_matchers() -> list[str]:
    from ufm_coreg.model.weights import default_weights_available

    return ["classical", "ufm"] if default_weights_available() else ["classical"]


def load() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def markdown(rows: list[dict]) -> str:
    out = ["| size | Mpix | method | end-to-end s | match s | fit s | verdict s | write s | tiles | "
           "tiles/s (end-to-end) | tiles/s (match) | peak RSS MB | × rasterio | check RMSE px | load |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r.get("timings") or {}
        f = lambda v, nd=1: "–" if v is None else f"{v:.{nd}f}"  # noqa: E731
        if "error" in r:
            out.append(f"| {r['size']} | {r['size'] ** 2 / 1e6:.1f} | {r['method']} | {r['error']} |" + " |" * 11)
            continue
        tiles = r.get("tiles")
        tps = tiles / r["wall_s"] if tiles else None
        tpm = tiles / t["match"] if tiles and t.get("match") else None
        out.append(f"| {r['size']} | {r['size'] ** 2 / 1e6:.1f} | {r['method']} | {f(r['wall_s'])} | {f(t.get('match'))} | "
                   f"{f(t.get('fit'))} | {f(t.get('verdict'))} | {f(t.get('write'))} | {tiles if tiles is not None else '–'} | {f(tps, 2)} | {f(tpm, 2)} | "
                   f"{f(r.get('peak_rss_mb'), 0)} | {f(r.get('ratio'), 2)} | {f(r.get('check_rmse_px'), 3)} | "
                   f"{r.get('load', ['?'])[0]} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 2500, 5000, 10000])
    ap.add_argument("--matchers", default=None, help="engine matchers, comma-separated (default: classical, "
                                                     "plus ufm when trained default weights are installed)")
    ap.add_argument("--device", default=None, help="device for UFM (auto|cpu|cuda)")
    ap.add_argument("--no-gdalwarp", action="store_true", help="skip the gdalwarp baseline")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None, help="keep the rasters in this folder")
    args = ap.parse_args(argv)
    from ufm_coreg.demo import warp_matrix, write_synthetic

    matchers = [m.strip() for m in args.matchers.split(",") if m.strip()] if args.matchers else default_matchers()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ufm-speed-"))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    t_all = time.perf_counter()
    try:
        for size in args.sizes:
            d = root / f"s{size}"
            d.mkdir(exist_ok=True)
            S = warp_matrix((size, size), (3.3, -2.6), 0.2, 1.001)
            ref, mov = d / "reference.tif", d / "moving.tif"
            t = time.perf_counter()
            write_synthetic(ref, size, size, None, 0, noise=0.003, noise_seed=1)
            write_synthetic(mov, size, size, S, 0, radiometry=(1.6, 0.9, 0.05), noise=0.003, noise_seed=2)
            gen = time.perf_counter() - t
            base = {"moving": str(mov), "reference": str(ref), "size": size}
            r = _child(RASTERIO_CHILD, {**base, "output": str(d / "rasterio.tif")})
            rows.append({"size": size, "method": "rasterio", "gen_s": gen, "load": load(), **r})
            rio = r.get("wall_s")
            if not args.no_gdalwarp:
                rows.append({"size": size, "method": "gdalwarp", "load": load(), **_gdalwarp(ref, mov, d / "gdalwarp.tif")})
            for m in matchers:
                r = _child(ENGINE_CHILD, {**base, "matcher": m, "device": args.device, "S": S.tolist(),
                                          "output": str(d / f"aligned_{m}.tif")})
                rows.append({"size": size, "method": f"engine:{m}", "load": load(), **r})
            for x in rows:
                if x["size"] == size and rio and "wall_s" in x:
                    x["ratio"] = x["wall_s"] / rio
            if not args.keep:
                for f in d.glob("*.tif"):  # free the disk before the next size
                    f.unlink()
            done = [x for x in rows if x["size"] == size]
            print(f"{size}: " + ", ".join(f"{x['method']} {x.get('wall_s', float('nan')):.1f} s" for x in done),
                  file=sys.stderr, flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    md = markdown(rows)
    print(md)
    result = {"rows": rows, "sizes": args.sizes, "matchers": matchers, "seconds": time.perf_counter() - t_all}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.markdown:
        args.markdown.write_text(md)
    return result


if __name__ == "__main__":
    main()
