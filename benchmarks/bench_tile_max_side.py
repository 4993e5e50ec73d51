"""UFM on one engine tile: the network's input size (``max_side``) and guided re-matching, timed.

The engine matches 512-px tiles; the UFM network was trained on 112-192 px crops. This prints, for a
few 512² tiles of the scale benchmark's synthetic SAR -> optical scene (the same texture, speckle and
known (3.35, -2.6) px shift as ``bench_scale_dask.py``, here a 2,048² scene written to a temporary
folder), per matcher setting: seconds per tile (after a warm-up call), the network's coarse matches,
the matches returned, whether guided re-matching replaced them, and the median distance of the
returned matches from the known shift (px)::

    python benchmarks/bench_tile_max_side.py                        # settings: see SETTINGS
    python benchmarks/bench_tile_max_side.py --tiles 4 --json OUT.json

Numbers, not a timed test; nothing else should run on the machine meanwhile.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from ufm_coreg.matching.presets import PRESET_FIELDS, PRESETS, split_options  # noqa: E402

#: the scene preset's fields that differ from the pair preset's (no pair-level verification, no
#: hypotheses, no recheck, no fine pass, no crop), as flat options
SCENE_TILE_OPTIONS = {k: getattr(PRESETS["scene"], k) for k in PRESET_FIELDS
                      if getattr(PRESETS["scene"], k) != getattr(PRESETS["pair"], k)}
#: (label, Matcher options and preset fields, flat); guided_step 64 is what the engine uses on a 64-tile
#: scene, and every row has the engine's scene preset; "network 512" is the full tile (max_side None)
SETTINGS = [
    ("network 512, no guided", {"max_side": None, "guided": False, **SCENE_TILE_OPTIONS}),
    ("network 512, guided step 64", {"max_side": None, "guided_step": 64, **SCENE_TILE_OPTIONS}),
    ("network 384, guided step 64 (engine default)", {"max_side": 384, "guided_step": 64, **SCENE_TILE_OPTIONS}),
    ("network 256, guided step 64", {"max_side": 256, "guided_step": 64, **SCENE_TILE_OPTIONS}),
]


def main(argv=None) -> int:
    import rasterio
    from rasterio.windows import Window

    from bench_scale_dask import SHIFT, write_scene
    from ufm_coreg.matching.ufm import Matcher

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048, help="scene side written (px)")
    ap.add_argument("--tiles", type=int, default=3, help="tiles along the scene's diagonal")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    d = Path(tempfile.mkdtemp(prefix="ufm-bench-tile-"))
    ref, mov = d / "ref.tif", d / "sar.tif"
    write_scene(ref, args.size, "optical")
    write_scene(mov, args.size, "sar", SHIFT)
    starts = np.linspace(0, args.size - 512, args.tiles).round().astype(int)
    tiles = []
    with rasterio.open(mov) as a, rasterio.open(ref) as b:
        for s in starts:
            w = Window(int(s), int(s), 512, 512)
            tiles.append((a.read(1, window=w), b.read(1, window=w).astype(np.float32)))
    rows = []
    for label, opts in SETTINGS:
        m = Matcher.from_pretrained(**split_options(opts))
        m.match(*tiles[0], ("sar", "optical"))  # warm-up
        for k, (mv, rf) in enumerate(tiles):
            t = time.perf_counter()
            res = m.match(mv, rf, ("sar", "optical"))
            sec = time.perf_counter() - t
            # moving pixel q shows the reference content at q + SHIFT
            err = np.linalg.norm(res.keypoints1 - res.keypoints0 - np.asarray(SHIFT), axis=1)
            row = {"setting": label, "options": opts, "tile": k, "seconds": round(sec, 3),
                   "n_coarse": res.extras.get("n_coarse"), "n_matches": len(res),
                   "guided": bool(res.extras.get("guided")),
                   "median_error_px": round(float(np.median(err)), 3) if len(err) else None}
            rows.append(row)
            print(f"{label:46s} tile {k}: {sec:5.2f} s, {row['n_coarse']} coarse, {len(res)} matches, "
                  f"guided {row['guided']!s:5}, median error {row['median_error_px']} px", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    for p in d.iterdir():
        p.unlink()
    d.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
