"""A scene benchmark case under warps drawn at random instead of the benchmark's fixed three.

``benchmarks/bench_scenes.py`` moves each case by one shift, one affine and one second-order
polynomial; a method tuned on those three numbers may not hold for others. Here each warp is
``KIND:K`` with K a seed: ``shift:K`` a shift of up to ± 4 px per axis, ``affine:K`` a rotation of
up to ± 0.5°, a scale of up to ± 0.4 % and a shift of up to ± 2.5 px about the grid's centre,
``poly2:K`` a second-order polynomial with coefficients up to ± 1.5 px in the normalised
coordinates of :func:`bench_scenes.warp_fn`. Each case is prepared and run through the engine as
the benchmark runs it; the line per warp gives the RMSE before and after at the benchmark's check
points (bench px), the verdict, the model and the GCP count.

    python experiments/study_scene_warps.py --case l8c-thermal-red --warps shift:1 shift:2 affine:1 poly2:1
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def random_warp(name: str):
    """``(kind, warp_fn)`` for ``KIND:K`` (module doc); ``warp_fn(kind, w, h)`` as
    :func:`bench_scenes.warp_fn`."""
    kind, k = name.split(":")
    if kind not in ("shift", "affine", "poly2"):
        raise SystemExit(f"unknown warp kind {kind!r} in {name!r}: use shift:K, affine:K or poly2:K")
    rng = np.random.default_rng(100 + int(k))

    def fn(_kind, w, h):
        c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        if kind == "shift":
            d = rng.uniform(-4, 4, 2)
            return lambda q: np.asarray(q, float) + d
        if kind == "affine":
            a = math.radians(rng.uniform(-0.5, 0.5))
            sc = 1 + rng.uniform(-0.004, 0.004)
            d = rng.uniform(-2.5, 2.5, 2)
            A = sc * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            return lambda q: (np.asarray(q, float) - c) @ A.T + c + d
        co = rng.uniform(-1.5, 1.5, 10)

        def S(q):
            q = np.asarray(q, float)
            u, v = (q[..., 0] - c[0]) / c[0], (q[..., 1] - c[1]) / c[1]
            dx = co[0] + co[1] * u * u + co[2] * u * v + co[3] * v + co[4] * v * v
            dy = co[5] + co[6] * v * v + co[7] * u * u + co[8] * u + co[9] * u * v
            return q + np.stack([dx, dy], -1)
        return S
    return kind, fn


def main(argv=None) -> list[dict]:
    import bench_scenes as B

    from ufm_coreg.datasets import data_root

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="l8c-thermal-red")
    ap.add_argument("--warps", nargs="+", default=[f"{k}:{i}" for k in ("shift", "affine", "poly2") for i in (1, 2, 3)])
    ap.add_argument("--matcher", default="auto")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    root = data_root()
    case = {c.name: c for c in B.CASES}[args.case]
    rows, fixed = [], B.warp_fn
    try:
        with tempfile.TemporaryDirectory(prefix="scene-warps-") as tmp:
            for name in args.warps:
                kind, B.warp_fn = random_warp(name)
                prep = B.prepare(case, kind, root, Path(tmp) / name.replace(":", "_"))
                r = B.run_engine(prep, args.matcher)
                F = r.pop("F")
                r.pop("F_fit", None)
                err = B.error_stats(prep.errors(F))["rmse_px"] if F is not None else None
                before = B.error_stats(prep.errors(lambda X: X))["rmse_px"]
                row = {"warp": name, "before_px": before, "status": r["status"], "verdict": r.get("verdict"),
                       "model": r.get("model"), "n_points": r.get("n_points"), "error_px": err}
                rows.append(row)
                print(f"{name:9s} before {before:.3f} {r['status']:8s} {str(r.get('verdict')):22s} "
                      f"{str(r.get('model')):6s} n={r.get('n_points')} after {err if err is None else round(err, 3)}",
                      flush=True)
    finally:
        B.warp_fn = fixed
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
