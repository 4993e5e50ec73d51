"""Engine scaling benchmark: wall time and peak memory of ``coregister`` as the scene grows.

Synthetic pairs of 2,500², 5,000² and 10,000² pixels (uint16, the project's own terrain-like texture,
see ufm_coreg.demo) are written block by block to a temporary folder; each size is then aligned in a
fresh child process (classical matcher, default settings, COG output on the reference grid) and the
child reports its peak resident memory (``resource.getrusage``) and wall time. Peak memory must stay
flat as the scene grows: every read and write is windowed.

    python benchmarks/bench_engine_scale.py [--sizes 2500 5000 10000] [--keep DIR]

Not a timed test: numbers depend on the machine (and on whatever else runs on it).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
t_import = time.perf_counter()
from ufm_coreg.api import coregister
from ufm_coreg.demo import DemoPair, check_point_errors
import numpy as np
rss_import = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
args = json.loads(sys.argv[1])
t0 = time.perf_counter()
res = coregister(args["moving"], args["reference"], output=args["output"], matcher="classical", overwrite=True)
wall = time.perf_counter() - t0
pair = DemoPair(args["reference"], args["moving"], np.array(args["S"]), {"size": args["size"]})
err = check_point_errors(pair, res.transform)
print(json.dumps({
    "wall_s": wall, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    "rss_after_import_mb": rss_import / 1024.0, "timings": res.report["timings"],
    "tiles": res.report["tiles"]["n_selected"], "n_gcps": len(res.gcps), "transform": res.transform.kind,
    "check_rmse_px": err["rmse_px"],
}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2500, 5000, 10000])
    ap.add_argument("--keep", type=Path, default=None, help="keep the rasters in this folder")
    args = ap.parse_args(argv)
    from ufm_coreg.demo import warp_matrix, write_synthetic

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ufm-bench-"))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for size in args.sizes:
            d = root / f"s{size}"
            d.mkdir(exist_ok=True)
            S = warp_matrix((size, size), (3.3, -2.6), 0.2, 1.001)
            ref, mov, out = d / "reference.tif", d / "moving.tif", d / "aligned.tif"
            t = time.perf_counter()
            write_synthetic(ref, size, size, None, 0, noise=0.003, noise_seed=1)
            write_synthetic(mov, size, size, S, 0, radiometry=(1.6, 0.9, 0.05), noise=0.003, noise_seed=2)
            gen = time.perf_counter() - t
            payload = json.dumps({"moving": str(mov), "reference": str(ref), "output": str(out), "S": S.tolist(),
                                  "size": size})
            p = subprocess.run([sys.executable, "-c", CHILD, payload], capture_output=True, text=True)
            if p.returncode:
                print(p.stderr, file=sys.stderr)
                raise SystemExit(f"the child for size {size} failed")
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r.update(size=size, gen_s=gen, out_mb=out.stat().st_size / 2**20)
            rows.append(r)
            print(f"{size}: done in {r['wall_s']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB", file=sys.stderr, flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    print(f"{'size':>7} {'Mpix':>6} {'gen s':>7} {'wall s':>7} {'match s':>8} {'write s':>8} {'peak RSS MB':>12} "
          f"{'after import MB':>16} {'tiles':>6} {'GCPs':>5} {'model':>7} {'check RMSE px':>14}")
    for r in rows:
        t = r["timings"]
        print(f"{r['size']:>7} {r['size'] ** 2 / 1e6:>6.1f} {r['gen_s']:>7.1f} {r['wall_s']:>7.1f} {t.get('match', 0):>8.1f} "
              f"{t.get('write', 0):>8.1f} {r['peak_rss_mb']:>12.0f} {r['rss_after_import_mb']:>16.0f} {r['tiles']:>6} "
              f"{r['n_gcps']:>5} {r['transform']:>7} {r['check_rmse_px']:>14.3f}")
    return rows


if __name__ == "__main__":
    main()
