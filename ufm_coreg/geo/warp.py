"""Writing the aligned raster, window by window, and atomic outputs.

**Resampled output** (default): the output grid is the reference raster's grid (its CRS, pixel size,
alignment and extent). For every output block the chain

    output pixel centre -> reference map -> work px q -> T(q) (moving work px) -> map (reference CRS)
    -> moving CRS (pyproj, when the CRSs differ) -> moving native px

is evaluated on a lattice every ``LATTICE_STEP`` pixels (every pixel for lattices smaller than that)
and interpolated bilinearly in between (exact for affine chains; < 0.01 px for the smooth polynomial,
TPS and map-projection chains this engine produces). Only the moving window those coordinates need
is read, and ``cv2.remap`` samples it band by band, so peak memory depends on the block size, not on
the scene size. Pixels whose sample touches invalid moving data (nodata, mask, NaN/inf, outside)
become nodata, or are masked in an internal mask band when the moving raster has no nodata value.
All bands, dtype, nodata, band descriptions, colour interpretation, scales/offsets and units are kept.

Resampling kernels are OpenCV's (coordinates quantised to 1/32 px). Measured on real Sentinel-2
data, the sub-pixel position of fine detail moves by up to ~0.09 px (bilinear), ~0.06 px (cubic,
OpenCV's a = -0.75) and ~0.025 px (lanczos) at quarter-pixel offsets: pick ``lanczos`` when the
aligned raster is itself measured at that level.

**No-resample output** (shift/affine, same CRS): the moving pixels, copied block by block, with the
geotransform corrected exactly from ``T`` (:func:`corrected_geotransform`).

**Atomic outputs**: :class:`AtomicOutputs` hands out temporary paths in each target folder and
renames them all at the end (``os.replace``); on any error or interruption every temporary file is
removed, so no partial output is ever left behind.
"""
from __future__ import annotations

import logging
import math
import os
import uuid
from pathlib import Path

import numpy as np

from ..errors import ConfigError, OutputError
from ..progress import NullReporter, check_cancelled
from .grid import GridSpec, map_to_pixel, pixel_to_map, same_crs, transform_xy

log = logging.getLogger(__name__)

__all__ = [
    "AtomicOutputs",
    "write_aligned",
    "write_no_resample",
    "corrected_geotransform",
    "output_coordinates",
    "LATTICE_STEP",
]

#: the coordinate chain is evaluated every LATTICE_STEP output pixels and interpolated between
LATTICE_STEP = 8
#: extra moving pixels read around the needed window (the Lanczos kernel reaches 4 pixels)
READ_MARGIN = 4
#: a block whose moving window exceeds this many times the block's pixels is split
MAX_WINDOW_RATIO = 64

_CV2_INTERP = {"nearest": 0, "bilinear": 1, "cubic": 2, "lanczos": 4}  # cv2.INTER_* values
_CV2_DTYPES = {"uint8", "uint16", "int16", "float32", "float64"}


# --------------------------------------------------------------------------------------------------
# atomic outputs
# --------------------------------------------------------------------------------------------------


class AtomicOutputs:
    """Temporary files in the target folders, renamed into place by :meth:`commit`.

    Use as a context manager: leaving the block with an exception (``KeyboardInterrupt`` included)
    removes every temporary file; :meth:`commit` must be called explicitly on success.
    """

    def __init__(self):
        self._pending: list[tuple[Path, Path]] = []
        self._scratch: list[Path] = []
        self.committed: list[str] = []

    def temp_for(self, final) -> Path:
        """A temporary path next to ``final`` with the same extension (drivers pick by extension)."""
        final = Path(final)
        tmp = final.parent / f".{final.stem}.ufm-tmp-{uuid.uuid4().hex[:8]}{final.suffix}"
        self._pending.append((tmp, final))
        return tmp

    def scratch(self, near, suffix: str = ".tif") -> Path:
        """A temporary path removed at the end in any case."""
        near = Path(near)
        tmp = near.parent / f".{near.stem}.ufm-scratch-{uuid.uuid4().hex[:8]}{suffix}"
        self._scratch.append(tmp)
        return tmp

    @staticmethod
    def _remove(p: Path) -> None:
        for q in (p, Path(str(p) + ".aux.xml")):
            try:
                q.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:  # pragma: no cover - best effort
                log.warning("could not remove temporary file %s: %s", q, exc)

    def commit(self) -> list[str]:
        """Rename every temporary file to its final name; returns the final paths."""
        for p in self._scratch:
            self._remove(p)
        self._scratch.clear()
        for tmp, final in self._pending:
            if not tmp.exists():
                continue
            os.replace(tmp, final)
            aux = Path(str(tmp) + ".aux.xml")
            if aux.exists():
                os.replace(aux, Path(str(final) + ".aux.xml"))
            self.committed.append(str(final))
        self._pending.clear()
        return list(self.committed)

    def abort(self) -> None:
        for tmp, _ in self._pending:
            self._remove(tmp)
        for p in self._scratch:
            self._remove(p)
        self._pending.clear()
        self._scratch.clear()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None or self._pending or self._scratch:
            self.abort()
        return False


# --------------------------------------------------------------------------------------------------
# the coordinate chain
# --------------------------------------------------------------------------------------------------


def _lattice(n: int, step: int) -> np.ndarray:
    pts = np.arange(0, n, step, dtype=np.float64)
    if pts[-1] != n - 1:
        pts = np.append(pts, n - 1)
    return pts


def _interp_axis(values: np.ndarray, knots: np.ndarray, n: int, axis: int) -> np.ndarray:
    """Linear interpolation of ``values`` sampled at ``knots`` to 0..n-1 along ``axis``."""
    if len(knots) == n:
        return values
    x = np.arange(n, dtype=np.float64)
    i1 = np.clip(np.searchsorted(knots, x, side="right"), 1, len(knots) - 1)
    i0 = i1 - 1
    t = (x - knots[i0]) / (knots[i1] - knots[i0])
    if axis == 1:
        return values[:, i0] * (1 - t)[None, :] + values[:, i1] * t[None, :]
    return values[i0, :] * (1 - t)[:, None] + values[i1, :] * t[:, None]


def output_coordinates(out_grid: GridSpec, window, work_grid: GridSpec, T, moving_grid: GridSpec,
                       step: int = LATTICE_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Moving native pixel coordinates sampled by every pixel of ``window`` of ``out_grid``.

    Returns ``(mx, my)``, each (h, w) float64: the moving pixel-centre coordinates (x = column,
    y = row) for output pixels ``window.row_off + r``, ``window.col_off + c``. Non-finite where the
    chain is undefined.
    """
    c0, r0 = int(window.col_off), int(window.row_off)
    w, h = int(window.width), int(window.height)
    kx, ky = _lattice(w, step), _lattice(h, step)
    gx, gy = np.meshgrid(kx + c0, ky + r0)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    XY = pixel_to_map(out_grid.transform, pts)
    q = map_to_pixel(work_grid.transform, XY)
    m = T(q) if T is not None else q
    XYm = pixel_to_map(work_grid.transform, m)
    XYm = transform_xy(work_grid.crs_wkt, moving_grid.crs_wkt, XYm)
    n = map_to_pixel(moving_grid.transform, XYm)
    out = []
    for k in range(2):
        v = n[:, k].reshape(len(ky), len(kx))
        v = _interp_axis(v, kx, w, axis=1)
        v = _interp_axis(v, ky, h, axis=0)
        out.append(v)
    return out[0], out[1]


def corrected_geotransform(moving_grid: GridSpec, work_grid: GridSpec, T):
    """The exact corrected geotransform of the moving raster for a shift/affine ``T`` (same CRS).

    With ``G`` the moving pixel-centre -> map affine and ``W`` the work-grid one, the content of moving
    pixel ``m`` appears at work px ``q = W⁻¹ G m`` and truly lies at ``T⁻¹(q)``, so the corrected
    centre affine is ``W ∘ T⁻¹ ∘ W⁻¹ ∘ G``; the returned rasterio ``Affine`` is in the corner
    convention (the half-pixel applied on both sides).
    """
    from affine import Affine

    if not same_crs(moving_grid.crs_wkt, work_grid.crs_wkt):
        raise ConfigError(
            "--no-resample needs the moving raster in the reference CRS; reproject it first or drop --no-resample"
        )
    mat = T.matrix() if hasattr(T, "matrix") else None
    if mat is None:
        raise ConfigError(
            f"--no-resample works only with a shift or affine transform, not {T.kind}; use --transform shift "
            "or affine, or drop --no-resample"
        )
    half = Affine.translation(0.5, 0.5)
    G = Affine(*moving_grid.transform[:6]) @ half  # centre px -> map
    W = Affine(*work_grid.transform[:6]) @ half
    Tm = Affine(mat[0, 0], mat[0, 1], mat[0, 2], mat[1, 0], mat[1, 1], mat[1, 2])
    corrected_centre = W @ ~Tm @ ~W @ G
    return corrected_centre @ ~half


# --------------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------------


def _gtiff_profile(count, dtype, crs_wkt, transform, width, height, nodata, block):
    from rasterio.crs import CRS

    bx = min(block, _round16(width))
    by = min(block, _round16(height))
    prof = dict(
        driver="GTiff", count=count, dtype=dtype, crs=CRS.from_wkt(crs_wkt), transform=transform,
        width=width, height=height, nodata=nodata, BIGTIFF="IF_SAFER",
    )
    if width >= 16 and height >= 16:
        prof.update(tiled=True, blockxsize=max(16, bx), blockysize=max(16, by))
    return prof


def _round16(n: int) -> int:
    return max(16, int(n) // 16 * 16)


#: GDAL compresses the blocks of the output on all cores (GTiff and COG ``NUM_THREADS``); a user's
#: ``--co NUM_THREADS=1`` wins
_NUM_THREADS = "ALL_CPUS"


def _final_options(fmt: str, creation_options: dict, block: int) -> dict:
    co = {k.upper(): v for k, v in (creation_options or {}).items()}
    co.setdefault("NUM_THREADS", _NUM_THREADS)
    if fmt == "COG":
        co.setdefault("COMPRESS", "DEFLATE")
        co.setdefault("BLOCKSIZE", str(block))
        co.setdefault("BIGTIFF", "IF_SAFER")
    else:
        co.setdefault("COMPRESS", "DEFLATE")
    return co


def _scratch_options(fmt: str, co: dict) -> dict:
    """Creation options of the GTiff written block by block: the final options themselves for GTiff;
    for COG a fast DEFLATE scratch file (the COG copy at the end applies ``co``)."""
    if fmt == "COG":
        return {"compress": "DEFLATE", "zlevel": 1, "num_threads": co["NUM_THREADS"]}
    return {k.lower(): v for k, v in co.items()}


def _copy_metadata(src, dst) -> None:
    for i in range(1, src.count + 1):
        desc = src.descriptions[i - 1]
        if desc:
            dst.set_band_description(i, desc)
    try:
        dst.colorinterp = src.colorinterp
    except Exception:  # pragma: no cover - some combinations are refused by GDAL
        pass
    if any(s != 1.0 for s in src.scales):
        dst.scales = src.scales
    if any(o != 0.0 for o in src.offsets):
        dst.offsets = src.offsets
    if any(src.units):
        dst.units = src.units
    tags = src.tags()
    if tags:
        dst.update_tags(**tags)


def _out_dtype(src) -> str:
    dts = set(src.dtypes)
    if len(dts) == 1:
        return src.dtypes[0]
    return str(np.result_type(*src.dtypes))


def _remap_band(band: np.ndarray, valid: np.ndarray, mx, my, interp: int, out_dtype: str):
    """Sample one band at (mx, my) (window pixels); returns (values in out_dtype, valid bool)."""
    import cv2

    fill = band[valid].mean() if valid.any() else 0
    src = band if valid.all() else np.where(valid, band, fill).astype(band.dtype)
    work_dtype = str(src.dtype)
    if work_dtype not in _CV2_DTYPES:
        src = src.astype(np.float64)
    if work_dtype == "float64":
        src = src.astype(np.float64)
    vals = cv2.remap(src, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = cv2.remap(valid.astype(np.float32), mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ok = (m > 0.5) if interp == 0 else (np.abs(m - 1.0) < 1e-3)
    if work_dtype not in _CV2_DTYPES:
        info = np.iinfo(out_dtype) if np.issubdtype(np.dtype(out_dtype), np.integer) else None
        if info is not None:
            vals = np.clip(np.rint(vals), info.min, info.max)
        vals = vals.astype(out_dtype)
    elif str(vals.dtype) != out_dtype:
        vals = vals.astype(out_dtype)
    return vals, ok


def _windows(width: int, height: int, block: int):
    from rasterio.windows import Window

    for r in range(0, height, block):
        for c in range(0, width, block):
            yield Window(c, r, min(block, width - c), min(block, height - r))


def _read_valid(src, window, bands):
    """Per-band validity (C, h, w) from the masks and finiteness."""
    data = src.read(bands, window=window)
    masks = src.read_masks(bands, window=window) > 0
    if np.issubdtype(data.dtype, np.floating):
        masks &= np.isfinite(data)
    return data, masks


def _split(window):
    from rasterio.windows import Window

    w, h = int(window.width), int(window.height)
    c, r = int(window.col_off), int(window.row_off)
    hw, hh = max(1, w // 2), max(1, h // 2)
    parts = [Window(c, r, hw, hh), Window(c + hw, r, w - hw, hh), Window(c, r + hh, hw, h - hh),
             Window(c + hw, r + hh, w - hw, h - hh)]
    return [p for p in parts if p.width > 0 and p.height > 0]


def _warp_block(src, dst, window, out_grid, work_grid, T, moving_grid, interp, per_band, out_dtype,
                nodata, use_mask):
    from rasterio.windows import Window

    h, w = int(window.height), int(window.width)
    count = src.count
    mx, my = output_coordinates(out_grid, window, work_grid, T, moving_grid)
    finite = np.isfinite(mx) & np.isfinite(my)
    out = np.zeros((count, h, w), out_dtype)
    if nodata is not None:
        out[:] = nodata
    ok_all = np.zeros((count, h, w), bool)
    if finite.any():
        xs, ys = mx[finite], my[finite]
        c0 = max(0, int(math.floor(xs.min())) - READ_MARGIN)
        r0 = max(0, int(math.floor(ys.min())) - READ_MARGIN)
        c1 = min(moving_grid.width, int(math.ceil(xs.max())) + READ_MARGIN + 1)
        r1 = min(moving_grid.height, int(math.ceil(ys.max())) + READ_MARGIN + 1)
        if c1 > c0 and r1 > r0:
            if (c1 - c0) * (r1 - r0) > MAX_WINDOW_RATIO * max(h * w, 256) and h * w > 256:
                for part in _split(window):
                    _warp_block(src, dst, part, out_grid, work_grid, T, moving_grid, interp, per_band,
                                out_dtype, nodata, use_mask)
                return
            win = Window(c0, r0, c1 - c0, r1 - r0)
            data, valid = _read_valid(src, win, list(range(1, count + 1)))
            if not per_band:
                valid[:] = valid.all(axis=0)[None]
            fx = np.where(finite, mx - c0, -10.0).astype(np.float32)
            fy = np.where(finite, my - r0, -10.0).astype(np.float32)
            for b in range(count):
                vals, ok = _remap_band(data[b], valid[b], fx, fy, interp, out_dtype)
                if nodata is not None:
                    vals = np.where(ok, vals, np.asarray(nodata, dtype=out_dtype))
                out[b] = vals
                ok_all[b] = ok
    dst.write(out, window=window)
    if use_mask:
        dst.write_mask((ok_all.all(axis=0) * 255).astype(np.uint8), window=window)


def _finish(tmp_gtiff: Path, final_tmp: Path, fmt: str, co: dict) -> None:
    """GTiff scratch -> final temp path (a COG copy, or a rename for GTiff)."""
    if fmt == "COG":
        from rasterio.shutil import copy as rio_copy

        rio_copy(str(tmp_gtiff), str(final_tmp), driver="COG", **co)
    else:
        os.replace(tmp_gtiff, final_tmp)


def write_aligned(moving_path: str, out_grid: GridSpec, work_grid: GridSpec, T, target: Path,
                  outputs: AtomicOutputs, resampling: str = "cubic", fmt: str = "COG",
                  creation_options: dict | None = None, block_size: int = 512, reporter=None) -> dict:
    """Warp every band of ``moving_path`` onto ``out_grid`` with ``T`` into a temp file for ``target``.

    ``T`` maps work px (reference) to work px (moving); ``None`` writes the moving raster as it is
    georeferenced now (identity). Returns a summary dict (path, size, blocks, dtype, nodata, mask).
    """
    import rasterio

    reporter = reporter or NullReporter()
    if resampling not in _CV2_INTERP:
        raise ConfigError(f"unknown resampling {resampling!r}; use one of {', '.join(_CV2_INTERP)}")
    interp = _CV2_INTERP[resampling]
    final_tmp = outputs.temp_for(target)
    scratch = outputs.scratch(target) if fmt == "COG" else final_tmp
    co = _final_options(fmt, creation_options or {}, block_size)
    with rasterio.open(moving_path) as src:
        moving_grid = GridSpec(src.crs.to_wkt(), tuple(src.transform)[:6], src.width, src.height)
        out_dtype = _out_dtype(src)
        nodata = src.nodata
        use_mask = nodata is None
        per_band = nodata is not None
        prof = _gtiff_profile(src.count, out_dtype, out_grid.crs_wkt, out_grid.affine, out_grid.width,
                              out_grid.height, nodata, block_size)
        prof.update(_scratch_options(fmt, co))
        wins = list(_windows(out_grid.width, out_grid.height, block_size))
        with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True):  # nested in the caller's gdal_env
            with rasterio.open(scratch, "w", **prof) as dst:
                _copy_metadata(src, dst)
                for i, win in enumerate(wins):
                    check_cancelled(reporter)
                    _warp_block(src, dst, win, out_grid, work_grid, T, moving_grid, interp, per_band,
                                out_dtype, nodata, use_mask)
                    reporter.progress((i + 1) / len(wins), f"writing block {i + 1}/{len(wins)}")
            check_cancelled(reporter)
            _finish(scratch, final_tmp, fmt, co)
    return {
        "path": str(target), "format": fmt, "width": out_grid.width, "height": out_grid.height,
        "dtype": out_dtype, "nodata": None if nodata is None else (float(nodata) if np.isfinite(nodata) else str(nodata)),
        "mask": "internal mask band" if use_mask else "nodata", "blocks": len(wins), "resampling": resampling,
        "creation_options": co,
    }


def write_no_resample(moving_path: str, corrected, target: Path, outputs: AtomicOutputs, fmt: str = "COG",
                      creation_options: dict | None = None, block_size: int = 512, reporter=None) -> dict:
    """Copy the moving raster block by block with the geotransform ``corrected`` (an ``Affine``)."""
    import rasterio

    reporter = reporter or NullReporter()
    final_tmp = outputs.temp_for(target)
    scratch = outputs.scratch(target) if fmt == "COG" else final_tmp
    co = _final_options(fmt, creation_options or {}, block_size)
    with rasterio.open(moving_path) as src:
        out_dtype = _out_dtype(src)
        use_mask = src.nodata is None and any(
            f.name in ("per_dataset", "alpha") for flags in src.mask_flag_enums for f in flags
        )
        prof = _gtiff_profile(src.count, out_dtype, src.crs.to_wkt(), corrected, src.width, src.height,
                              src.nodata, block_size)
        prof.update(_scratch_options(fmt, co))
        wins = list(_windows(src.width, src.height, block_size))
        with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True):  # nested in the caller's gdal_env
            with rasterio.open(scratch, "w", **prof) as dst:
                _copy_metadata(src, dst)
                for i, win in enumerate(wins):
                    check_cancelled(reporter)
                    dst.write(src.read(window=win, out_dtype=out_dtype), window=win)
                    if use_mask:
                        dst.write_mask(src.dataset_mask(window=win), window=win)
                    reporter.progress((i + 1) / len(wins), f"copying block {i + 1}/{len(wins)}")
            check_cancelled(reporter)
            _finish(scratch, final_tmp, fmt, co)
    return {
        "path": str(target), "format": fmt, "width": src.width, "height": src.height, "dtype": out_dtype,
        "transform": list(corrected)[:6], "resampling": "none (original pixels, corrected geotransform)",
        "creation_options": co,
    }


def check_output_path(path, inputs: list[str], overwrite: bool, what: str = "output") -> Path:
    """Validate an output path: not an input, absent unless ``overwrite``, in a writable folder."""
    p = Path(os.fspath(path)).expanduser()
    try:
        resolved = p.resolve()
    except OSError:  # pragma: no cover
        resolved = p.absolute()
    for inp in inputs:
        ip = Path(inp)
        same = resolved == ip.resolve()
        if not same and p.exists():
            try:
                same = os.path.samefile(p, ip)
            except OSError:
                same = False
        if same:
            raise OutputError(
                f"{what} {p} is the same file as the input {ip}; inputs are never modified, choose another {what} path"
            )
    if p.is_dir():
        raise OutputError(f"{what} {p} is a folder; give a file path")
    if p.exists() and not overwrite:
        raise OutputError(f"{what} {p} already exists; use --overwrite to replace it or choose another path")
    folder = resolved.parent
    if not folder.is_dir():
        raise OutputError(f"the folder of the {what} {p} does not exist; create {folder} first")
    if not _writable(folder):
        raise OutputError(
            f"the folder {folder} is not writable, so the {what} cannot be written there; choose a writable folder"
        )
    return resolved


def _writable(folder: Path) -> bool:
    """True when a file can really be created in ``folder`` (``os.access`` is not enough for root or
    read-only mounts)."""
    import tempfile

    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        fd, name = tempfile.mkstemp(prefix=".ufm-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    try:
        os.unlink(name)
    except OSError:  # pragma: no cover
        pass
    return True
