"""Scale benchmark: a whole 10,980² scene pair, in-process vs Dask (1 and 2 workers), against a plain warp.

What it does, all in one run (printed numbers, not a timed test):

1. Writes a synthetic scene pair as tiled GeoTIFFs in a temporary folder, block by block (never the
   whole scene in memory): an *optical* reference (uint16, the project's terrain-like texture,
   :mod:`ufm_coreg.demo`) and a *SAR-like* moving image of the same texture displaced by a known
   sub-pixel shift (backscatter ``0.03 + 0.5 t²``, 4-look Gamma speckle, in dB, float32). Unless
   ``--no-optical``, also an *optical* moving image (another radiometry, noise) with the same shift
   (the classical matcher's case).
2. Co-registers each pair in a fresh child process with the in-process executor and with a Dask
   ``LocalCluster`` of 1 and 2 worker processes (``threads_per_worker=1``), writing the aligned scene
   (GTiff, DEFLATE, cubic) on the reference grid. The parent samples the resident memory of the
   child and all its descendants (psutil, every 50 ms; RSS summed over processes, so shared pages
   count once per process) and reports the peak, and the CPU seconds (user + system) of the tree
   (less sensitive than wall time to a busy machine).
3. Times a plain window-wise warp of the same moving scene onto the reference grid with
   ``rasterio.warp.reproject`` (GDAL's warper, cubic, same output format), for comparison.
4. Peak RSS of the in-process run on 2,500², 5,000² and 10,000² crops of the optical pair (flat).

    python benchmarks/bench_scale_dask.py [--size 10980] [--sweep 2500 5000 10000] [--keep DIR] [--json OUT]
    python benchmarks/bench_scale_dask.py --sar-matcher ufm --weights runs/stage2.pt
    python benchmarks/bench_scale_dask.py --no-optical --no-dask --sweep --keep DIR --matcher-options '{"max_side": 256}'

The SAR -> optical pair uses ``--sar-matcher`` (default ``auto``: UFM once default weights are
shipped, else the structural matcher) with ``--weights``; the optical -> optical pair and the sweep use
the classical matcher (what ``auto`` picks for a same-modality pair). The load average of the machine
is printed with every number (shared machines make timings noisy).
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

import numpy as np

SHIFT = (3.35, -2.6)  # moving pixel q shows the reference content at q + SHIFT, so T(p) = p - SHIFT

CHILD = r"""
import json, sys, time
import numpy as np

def main():
    args = json.loads(sys.argv[1])
    t_import = time.perf_counter()
    if args["kind"] == "warp":
        import rasterio
        from rasterio.warp import reproject, Resampling
        from affine import Affine
        t0 = time.perf_counter()
        with rasterio.Env(GDAL_CACHEMAX=64 * 2**20):
            with rasterio.open(args["moving"]) as src, rasterio.open(args["reference"]) as ref:
                prof = dict(driver="GTiff", width=ref.width, height=ref.height, count=1, dtype=src.dtypes[0],
                            crs=ref.crs, transform=ref.transform, tiled=True, blockxsize=512, blockysize=512,
                            compress="DEFLATE", BIGTIFF="IF_SAFER", num_threads="ALL_CPUS")
                sx, sy = args["shift"]
                a = src.transform
                shifted = a * Affine.translation(sx, sy)  # the corrected georeferencing: pixel q lies at reference px q + shift
                with rasterio.open(args["output"], "w", **prof) as dst:
                    reproject(rasterio.band(src, 1), rasterio.band(dst, 1), src_transform=shifted, src_crs=src.crs,
                              dst_transform=ref.transform, dst_crs=ref.crs, resampling=Resampling.cubic,
                              warp_mem_limit=64)
        print(json.dumps({"status": "ok", "wall_s": time.perf_counter() - t0}))
        return
    from ufm_coreg.api import coregister
    from ufm_coreg.errors import UfmError
    ex, t_start = None, 0.0
    if args["kind"] == "dask":
        from ufm_coreg.execute.dask import DaskExecutor
        ts = time.perf_counter()
        ex = DaskExecutor(n_workers=args["workers"])
        t_start = time.perf_counter() - ts
    out = {"cluster_start_s": t_start}
    t0 = time.perf_counter()
    try:
        res = coregister(args["moving"], args["reference"], output=args["output"], executor=ex, **args["options"])
    except UfmError as exc:
        out.update(status="failed", error=str(exc).splitlines()[0], wall_s=time.perf_counter() - t0)
    else:
        n = args["size"]
        g = np.linspace(0.05 * n, 0.95 * n, 9)
        q = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        err = res.transform(q) - (q - np.asarray(args["shift"]))
        v = res.report.get("verdict")
        reasons = v.get("reasons") if isinstance(v, dict) else None
        out.update(status=res.status, verdict_reason=(reasons or [""])[0], wall_s=time.perf_counter() - t0,
                   timings=res.report["timings"],
                   transform=res.transform.kind, n_gcps=len(res.gcps), rmse_px=res.report["accuracy"]["rmse_px"],
                   check_rmse_px=float(np.sqrt((err ** 2).sum(1).mean())), executor=res.report["matcher"]["executor"],
                   tiles=res.report["tiles"]["n_selected"], n_raw=res.report["gcps"]["n_raw"])
    finally:
        if ex is not None:
            ex.close()
    print(json.dumps(out))

if __name__ == "__main__":
    main()
"""


# --------------------------------------------------------------------------------------------------
# synthetic scenes
# --------------------------------------------------------------------------------------------------


def _profile(size, dtype, nodata=None):
    from rasterio.transform import from_origin

    from ufm_coreg.demo import DEMO_CRS, DEMO_ORIGIN, DEMO_RES

    prof = dict(driver="GTiff", width=size, height=size, count=1, dtype=dtype, crs=DEMO_CRS,
                transform=from_origin(DEMO_ORIGIN[0], DEMO_ORIGIN[1], DEMO_RES, DEMO_RES), tiled=True,
                blockxsize=512, blockysize=512, BIGTIFF="IF_SAFER", nodata=nodata)
    if dtype == "uint16":
        prof.update(compress="DEFLATE", zlevel=1)
    return prof


def write_scene(path, size: int, kind: str, shift=(0.0, 0.0), seed: int = 0, block: int = 512) -> None:
    """Write a synthetic scene block by block. kind: ``optical`` (reference), ``optical2`` (another
    radiometry + noise), ``sar`` (speckled backscatter in dB). Pixel q shows the texture at q + shift."""
    import rasterio
    from rasterio.windows import Window

    from ufm_coreg.demo import DEMO_ORIGIN, DEMO_RES, _texture_separable

    dtype = "float32" if kind == "sar" else "uint16"
    x0, y0 = DEMO_ORIGIN
    with rasterio.open(path, "w", **_profile(size, dtype)) as dst:
        for bi, r in enumerate(range(0, size, block)):
            for bj, c in enumerate(range(0, size, block)):
                h, w = min(block, size - r), min(block, size - c)
                xs = x0 + (np.arange(c, c + w) + shift[0] + 0.5) * DEMO_RES
                ys = y0 - (np.arange(r, r + h) + shift[1] + 0.5) * DEMO_RES
                t = np.clip(_texture_separable(xs, ys, seed), 0.0, 1.0)
                rng = np.random.default_rng([seed, bi, bj, len(kind)])
                if kind == "sar":
                    sigma0 = 0.03 + 0.5 * t ** 2
                    speckle = rng.gamma(4.0, 1.0 / 4.0, t.shape)
                    out = (10.0 * np.log10(sigma0 * speckle)).astype(np.float32)
                elif kind == "optical2":
                    v = 0.9 * t ** 1.6 + 0.05 + rng.normal(0.0, 0.01, t.shape)
                    out = np.clip(np.rint(v * 20000 + 1000), 0, 65535).astype(np.uint16)
                else:
                    v = t + rng.normal(0.0, 0.003, t.shape)
                    out = np.clip(np.rint(v * 20000 + 1000), 0, 65535).astype(np.uint16)
                dst.write(out, 1, window=Window(c, r, w, h))


def crop(src_path, dst_path, size: int) -> None:
    """The top-left ``size``² window of a scene as its own tiled GeoTIFF (block copies, no texture)."""
    import rasterio
    from rasterio.windows import Window

    with rasterio.open(src_path) as src:
        prof = dict(src.profile)
        prof.update(width=size, height=size, transform=src.window_transform(Window(0, 0, size, size)))
        with rasterio.open(dst_path, "w", **prof) as dst:
            for r in range(0, size, 1024):
                for c in range(0, size, 1024):
                    win = Window(c, r, min(1024, size - c), min(1024, size - r))
                    dst.write(src.read(1, window=win), 1, window=win)


# --------------------------------------------------------------------------------------------------
# measuring a child process tree
# --------------------------------------------------------------------------------------------------


def run_child(payload: dict, workdir: Path, interval: float = 0.05) -> dict:
    """Run CHILD with ``payload``; returns its JSON line plus ``peak_rss_mb`` (the process tree, sampled)."""
    import psutil

    out_f, err_f = workdir / "child.out", workdir / "child.err"
    load0 = os.getloadavg()
    with open(out_f, "w") as fo, open(err_f, "w") as fe:
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(payload)], stdout=fo, stderr=fe)
        root = psutil.Process(p.pid)
        peak, n_procs, cpu = 0, 1, {}
        while p.poll() is None:
            total = 0
            try:
                procs = [root, *root.children(recursive=True)]
            except psutil.Error:
                procs = []
            for q in procs:
                try:
                    total += q.memory_info().rss
                    ct = q.cpu_times()
                    cpu[q.pid] = ct.user + ct.system  # the last figure seen per process
                except psutil.Error:
                    pass
            peak, n_procs = max(peak, total), max(n_procs, len(procs))
            time.sleep(interval)
        elapsed = time.perf_counter() - t0
    text = out_f.read_text().strip().splitlines()
    if p.returncode or not text:
        sys.stderr.write(err_f.read_text()[-3000:])
        raise SystemExit(f"the child ({payload['kind']}) failed with exit code {p.returncode}")
    res = json.loads(text[-1])
    res.update(peak_rss_mb=peak / 2**20, processes=n_procs, child_s=elapsed, cpu_s=sum(cpu.values()),
               load_before=load0[0],
               load_after=os.getloadavg()[0])
    return res


# --------------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=10980)
    ap.add_argument("--sweep", type=int, nargs="*", default=[2500, 5000, 10000])
    ap.add_argument("--no-optical", action="store_true", help="skip the optical -> optical variant")
    ap.add_argument("--no-sar", action="store_true", help="skip the SAR -> optical pair")
    ap.add_argument("--keep", type=Path, default=None, help="keep the rasters in this folder")
    ap.add_argument("--json", type=Path, default=None, help="write every measurement to this JSON file")
    ap.add_argument("--sar-matcher", default="auto", help="matcher of the SAR -> optical pair (default auto)")
    ap.add_argument("--weights", default=None, help="UFM weights (name or file) for --sar-matcher ufm")
    ap.add_argument("--matcher-options", default=None,
                    help='JSON options of the SAR pair\'s matcher, e.g. \'{"max_side": 256}\' (default none)')
    ap.add_argument("--no-dask", action="store_true", help="the in-process run only (no Dask cluster runs)")
    args = ap.parse_args(argv)

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ufm-bench-dask-"))
    root.mkdir(parents=True, exist_ok=True)
    n = args.size
    log = {"size": n, "shift": SHIFT, "uptime_start": _uptime(), "runs": [], "sar_matcher": args.sar_matcher,
           "weights": args.weights, "matcher_options": args.matcher_options}

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    try:
        ref = root / "optical_ref.tif"
        pairs = []
        t = time.perf_counter()
        if not ref.exists():
            write_scene(ref, n, "optical")
        say(f"reference {n}² written in {time.perf_counter() - t:.0f} s")
        if not args.no_sar:
            mov = root / "sar_moving.tif"
            t = time.perf_counter()
            if not mov.exists():
                write_scene(mov, n, "sar", SHIFT)
            say(f"SAR moving written in {time.perf_counter() - t:.0f} s")
            pairs.append(("sar->optical", mov, {"moving_modality": "sar", "reference_modality": "optical",
                                                "matcher": args.sar_matcher, **({"weights": args.weights} if args.weights else {}),
                                                **({"matcher_options": json.loads(args.matcher_options)}
                                                   if args.matcher_options else {})}))
        if not args.no_optical:
            mov = root / "optical_moving.tif"
            t = time.perf_counter()
            if not mov.exists():
                write_scene(mov, n, "optical2", SHIFT)
            say(f"optical moving written in {time.perf_counter() - t:.0f} s")
            pairs.append(("optical->optical", mov, {"moving_modality": "optical", "reference_modality": "optical"}))
        base = {"matcher": "classical", "format": "GTiff", "resampling": "cubic", "overwrite": True}
        if _accepts("force"):  # write even when the verdict refuses: the timing covers the whole pipeline
            base["force"] = True
        log["options"] = base

        for name, mov, mods in pairs:
            out = root / "aligned.tif"
            warp = run_child({"kind": "warp", "moving": str(mov), "reference": str(ref), "output": str(out),
                              "shift": SHIFT}, root)
            warp.update(pair=name, run="rasterio reproject (plain warp)")
            log["runs"].append(warp)
            say(f"{name}: plain warp {warp['wall_s']:.1f} s, {warp['peak_rss_mb']:.0f} MB")
            runs = (("in-process", "inproc", 0),) + (() if args.no_dask else (("dask, 1 worker", "dask", 1),
                                                                             ("dask, 2 workers", "dask", 2)))
            for label, kind, workers in runs:
                r = run_child({"kind": kind, "workers": workers, "moving": str(mov), "reference": str(ref),
                               "output": str(out), "shift": SHIFT, "size": n, "options": {**base, **mods}}, root)
                r.update(pair=name, run=label)
                log["runs"].append(r)
                say(f"{name}: {label}: {r['status']} in {r['wall_s']:.1f} s, peak {r['peak_rss_mb']:.0f} MB"
                    + (f" ({r.get('error') or r.get('verdict_reason')})" if r["status"] != "aligned" else ""))
            out.unlink(missing_ok=True)

        sweep = []
        if args.sweep:
            src_mov = root / ("optical_moving.tif" if not args.no_optical else "sar_moving.tif")
            mods = ({"moving_modality": "optical", "reference_modality": "optical"} if not args.no_optical
                    else {"moving_modality": "sar", "reference_modality": "optical"})
            for s in args.sweep:
                d = root / f"crop{s}"
                d.mkdir(exist_ok=True)
                crop(ref, d / "ref.tif", s)
                crop(src_mov, d / "mov.tif", s)
                r = run_child({"kind": "inproc", "workers": 0, "moving": str(d / "mov.tif"),
                               "reference": str(d / "ref.tif"), "output": str(d / "aligned.tif"), "shift": SHIFT,
                               "size": s, "options": {**base, **mods}}, root)
                r.update(size=s, pair=src_mov.stem)
                sweep.append(r)
                say(f"sweep {s}²: {r['status']} in {r['wall_s']:.1f} s, peak {r['peak_rss_mb']:.0f} MB")
                shutil.rmtree(d, ignore_errors=True)
        log["sweep"] = sweep
        log["uptime_end"] = _uptime()
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)

    _print(log)
    if args.json:
        args.json.write_text(json.dumps(log, indent=1))
    return log


def _accepts(key: str) -> bool:
    from ufm_coreg.config import CoregConfig
    from ufm_coreg.errors import ConfigError

    try:
        CoregConfig.from_dict({key: True})
    except ConfigError:
        return False
    return True


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:  # pragma: no cover
        return "load average: %.2f, %.2f, %.2f" % os.getloadavg()


def _print(log: dict) -> None:
    n = log["size"]
    print(f"\nscene {n}² px ({n * n / 1e6:.0f} Mpx), known shift {log['shift']} px; SAR -> optical matcher "
          f"{log.get('sar_matcher', 'classical')}" + (f" (weights {log['weights']})" if log.get("weights") else "")
          + "; optical -> optical and the sweep: classical")
    print(f"machine at start: {log['uptime_start']}")
    print(f"options: {log.get('options')}")
    print(f"{'pair':<17} {'run':<31} {'status':<22} {'wall s':>7} {'plan s':>7} {'match s':>8} {'fit s':>6} "
          f"{'write s':>8} {'start s':>8} {'CPU s':>6} {'peak RSS MB':>12} {'procs':>5} {'GCPs':>6} {'model':>7} {'check px':>9} "
          f"{'load':>10}")
    for r in log["runs"]:
        t = r.get("timings", {})
        plan = t.get("open", 0) + t.get("plan", 0) + t.get("prepare", 0)
        fit = t.get("fit", 0) + t.get("verdict", 0)
        print(f"{r['pair']:<17} {r['run']:<31} {r['status']:<22} {r['wall_s']:>7.1f} {plan:>7.1f} "
              f"{t.get('match', 0):>8.1f} {fit:>6.1f} "
              f"{t.get('write', 0):>8.1f} {r.get('cluster_start_s', 0):>8.1f} {r['cpu_s']:>6.0f} {r['peak_rss_mb']:>12.0f} "
              f"{r['processes']:>5} {r.get('n_gcps', 0):>6} {r.get('transform', '-'):>7} "
              f"{r.get('check_rmse_px', float('nan')):>9.3f} {r['load_before']:>4.1f}-{r['load_after']:<4.1f}")
        if r["status"] == "failed":
            print(f"{'':<17} -> {r['error']}")
        elif r.get("verdict_reason") and r["status"] != "aligned":
            print(f"{'':<17} -> verdict: {r['verdict_reason']}")
    for pair in dict.fromkeys(r["pair"] for r in log["runs"]):
        rows = [r for r in log["runs"] if r["pair"] == pair]
        warp = next(r for r in rows if r["run"].startswith("rasterio"))
        for r in rows:
            if "timings" in r:
                t = r["timings"]
                budget = 3 * warp["wall_s"] + t.get("match", 0)
                print(f"{pair}, {r['run']}: {r['wall_s']:.1f} s vs 3 × warp + matching = {budget:.1f} s "
                      f"({'within' if r['wall_s'] <= budget else 'OVER'}); "
                      f"{'under' if r['wall_s'] < 60 else 'OVER'} 60 s")
    if log.get("sweep"):
        print(f"\npeak RSS of the in-process run vs scene size ({log['sweep'][0]['pair']} crops):")
        for r in log["sweep"]:
            print(f"  {r['size']:>6}²  {r['status']:<22} wall {r['wall_s']:6.1f} s  peak RSS {r['peak_rss_mb']:6.0f} MB  "
                  f"check {r.get('check_rmse_px', float('nan')):.3f} px  load {r['load_before']:.1f}")
    print(f"machine at end: {log.get('uptime_end')}")


if __name__ == "__main__":
    main()
