"""Landsat-8 thermal B10 -> red B4 over a cumulus field without a QA band: masks drawn from the two
bands, a coarser work grid, and what the engine makes of them.

The scene benchmark's ``l8c-thermal-red`` case (``benchmarks/bench_scenes.py``: the moving band
displaced by a known warp, the engine run as the benchmark runs it, the error at its 1000 check
points in 30 m px) with the engine's default matcher and:

- ``default``: the product's defaults (the cloud screen on the red side, masked correlation over
  the pixels clear in both: docs/trust.md);
- ``none``: no mask (the screen off, ``cloud_screen="none"``);
- ``red-ref``: the red band's bright pixels (median + 1 robust sigma after a 1.5 px Gaussian, the
  built-in screen's rule) grown by ``R`` px, as a reference mask file;
- ``field-ref``: where at least 10 % of a 31-px box is red-bright, grown by 12 px (the cloud field as
  a region), reference only;
- ``own``: red-bright on the reference and thermal-cold (median - 1 robust sigma) on the moving
  raster, each from its own band, grown by ``R`` px;
- ``same``: the red-bright mask grown by ``R`` px given for both sides (the same pixels of the grid);
- ``bqa-same``: the Landsat BQA cloud bits as the QA band of both sides (the QA grid is not moved
  with the displaced moving band, so the mask lies at the same pixels on both sides);
- ``res-<m>``: no mask (the screen off), ``work_resolution`` m (the band's content resolution is ~100 m:
  ``experiments/band_resolution.py`` measures 3.4 x its 30 m pixel).

A variant ending in ``+fill`` runs with the matchers' invalid pixels filled smoothly (a normalised
Gaussian convolution of the valid ones, sigma 8 px) before the normalisation's zero fill and before
the template features, which are then computed everywhere: the holes' outlines are no longer
structure the matchers can match (:func:`smooth_fill`; a study, not the product's behaviour).

    python experiments/study_thermal_masks.py [--case CASE] [--warps shift affine poly2] [--variants ...] [--json OUT]
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

VARIANTS = ("default", "none", "red-ref-12", "field-ref", "own-4", "own-12", "same-12", "bqa-same", "res-60", "res-90")


def _band(path: str) -> tuple[np.ndarray, np.ndarray, dict]:
    import rasterio

    with rasterio.open(path) as ds:
        a = ds.read(1).astype(np.float32)
        prof = ds.profile
        ok = a != ds.nodata if ds.nodata is not None else np.isfinite(a)
    return a, ok, prof


def _outlier(a: np.ndarray, ok: np.ndarray, sign: float) -> np.ndarray:
    """Pixels ``sign`` × (value - median) above 1 robust sigma, after a 1.5 px Gaussian."""
    import cv2

    v = a[ok]
    med = float(np.median(v))
    sig = 1.4826 * float(np.median(np.abs(v - med)))
    sm = cv2.GaussianBlur(np.where(ok, a, med).astype(np.float32), (0, 0), 1.5)
    return ok & (sign * (sm - med) > sig)


def _grow(m: np.ndarray, r: int) -> np.ndarray:
    import cv2

    if r <= 0:
        return m
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(m.astype(np.uint8), k) > 0


def _write_mask(masked: np.ndarray, prof: dict, path: Path) -> str:
    import rasterio

    prof = dict(prof, dtype="uint8", nodata=None, count=1)
    with rasterio.open(path, "w", **prof) as dst:
        dst.write((~masked).astype(np.uint8), 1)
    return str(path)


def _filled(img: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``img`` with its invalid pixels replaced by a normalised Gaussian (8 px) of the valid ones."""
    import cv2

    w = ok.astype(np.float32)
    num = cv2.GaussianBlur(np.where(ok, img, 0.0).astype(np.float32) * w, (0, 0), 8)
    den = cv2.GaussianBlur(w, (0, 0), 8)
    mean = float(img[ok].mean()) if ok.any() else 0.0
    return np.where(ok, img, np.where(den > 1e-3, num / np.maximum(den, 1e-6), mean)).astype(np.float32)


@contextlib.contextmanager
def smooth_fill():
    """The matchers' normalisation and template features with invalid pixels filled smoothly."""
    import ufm_coreg.matching.classical as classical
    import ufm_coreg.matching.opencv as opencv
    import ufm_coreg.matching.structural as structural
    import ufm_coreg.matching.ufm as ufm
    import ufm_coreg.modalities as modalities

    normalize, cfog = modalities.normalize, structural.cfog_features

    def filled_normalize(image, modality, valid=None):
        out = normalize(image, modality, valid)
        img = np.asarray(image)
        ok = np.isfinite(img if img.ndim == 2 else img.mean(axis=2))
        if valid is not None:
            ok &= np.asarray(valid, bool)
        return out if ok.all() or not ok.any() else _filled(out, ok)

    def filled_cfog(img, valid=None, orientations=9, sigma=0.5, cell_sigma=0.8):
        if valid is not None and not np.all(valid):
            img = _filled(np.asarray(img, np.float32), np.asarray(valid, bool))
        return cfog(img, None, orientations, sigma, cell_sigma)

    users = (modalities, classical, opencv, structural, ufm)
    try:
        for m in users:
            m.normalize = filled_normalize
        structural.cfog_features = filled_cfog
        yield
    finally:
        for m in users:
            m.normalize = normalize
        structural.cfog_features = cfog


def options(variant: str, prep, folder: Path, root: Path) -> dict:
    """Engine options (flat config keys) of one variant for one prepared case."""
    import cv2

    if variant == "default":
        return {}
    if variant == "none":
        return {"cloud_screen": "none"}
    if variant.startswith("res-"):
        return {"work_resolution": float(variant.split("-")[1]), "cloud_screen": "none"}
    if variant == "bqa-same":
        qa = str(root / "landsat8_sentinel2/landsat8/small_full_data_cloudy/l8_BQA.tif")
        return {"moving_qa": qa, "reference_qa": qa, "qa_classes": ["cloud"], "min_valid": 0.3}
    ref, rok, rprof = _band(prep.reference)
    mov, mok, mprof = _band(prep.moving)
    bright = _outlier(ref, rok, 1.0)
    r = int(variant.rsplit("-", 1)[1]) if variant[-1].isdigit() else 12
    if variant.startswith("red-ref"):
        return {"reference_mask": _write_mask(_grow(bright, r), rprof, folder / "ref.tif"), "min_valid": 0.3}
    if variant == "field-ref":
        field = cv2.blur(bright.astype(np.float32), (31, 31)) >= 0.1
        return {"reference_mask": _write_mask(_grow(field, 12), rprof, folder / "ref.tif"), "min_valid": 0.3}
    if variant.startswith("own"):
        cold = _outlier(mov, mok, -1.0)
        return {"reference_mask": _write_mask(_grow(bright, r), rprof, folder / "ref.tif"),
                "moving_mask": _write_mask(_grow(cold, r), mprof, folder / "mov.tif"), "min_valid": 0.3}
    if variant.startswith("same"):
        path = _write_mask(_grow(bright, r), rprof, folder / "same.tif")
        return {"reference_mask": path, "moving_mask": path, "min_valid": 0.3}
    raise ValueError(f"unknown variant {variant!r}")


def main(argv=None) -> list[dict]:
    import bench_scenes as B

    from ufm_coreg.datasets import data_root

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warps", nargs="+", default=["shift"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--case", default="l8c-thermal-red")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    root = data_root()
    case = {c.name: c for c in B.CASES}[args.case]
    rows = []
    with tempfile.TemporaryDirectory(prefix="thermal-masks-") as tmp:
        for warp in args.warps:
            prep = B.prepare(case, warp, root, Path(tmp) / warp)
            for v in args.variants:
                folder = Path(tmp) / warp / v
                folder.mkdir(parents=True, exist_ok=True)
                B.ENGINE_OPTIONS.clear()
                base, fill = (v[:-5], True) if v.endswith("+fill") else (v, False)
                B.ENGINE_OPTIONS.update(options(base, prep, folder, root))
                with smooth_fill() if fill else contextlib.nullcontext():
                    r = B.run_engine(prep, "auto")
                F, F_fit = r.pop("F"), r.pop("F_fit", None)
                err = B.error_stats(prep.errors(F))["rmse_px"] if F is not None else None
                fit = B.error_stats(prep.errors(F_fit))["rmse_px"] if F_fit is not None else None
                row = {"warp": warp, "variant": v, "status": r["status"], "verdict": r.get("verdict"),
                       "model": r.get("model"), "n_points": r.get("n_points"), "error_px": err, "fit_error_px": fit}
                rows.append(row)
                print(f"{warp:6s} {v:11s} {r['status']:8s} {str(r.get('verdict')):24s} {str(r.get('model')):6s} "
                      f"n={r.get('n_points')} applied {err if err is None else round(err, 3)} px, "
                      f"fitted {fit if fit is None else round(fit, 3)} px", flush=True)
    B.ENGINE_OPTIONS.clear()
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
