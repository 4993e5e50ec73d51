"""Acceptance: ``processing.run("ufm:coregister", ...)`` with the REAL engine on real imagery.

The pair is built here from the Landsat-8 red band in ../shared/data: the reference is a 384 x 384
crop, the moving image the same crop with its content displaced by a known sub-pixel shift
(2.4, -1.7) px (Fourier shift, same georeferencing). The engine (classical matcher, shift model)
must recover the shift, write an aligned raster that an independent phase correlation finds
aligned, a GCP layer and a .points file QGIS's georeferencer reads correctly. Cancelling stops the
engine; a pair that does not overlap gives the engine's one-line message.

The quality verdict (no shared data needed): a moving raster of pure noise on the reference's grid
is refused (the exception names the refusal, the log gets the reasons and suggestions, the report
and its tile map stay, no raster or GCP file is written); a raster matched with itself is "already
aligned" (the identity is applied and the pixels are unchanged).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("qgis.core", reason="qgis is not importable; tests/qgis run under /usr/bin/python3")

from qgis.core import (  # noqa: E402
    QgsCoordinateReferenceSystem,
    QgsProcessingException,
    QgsVectorLayer,
    QgsWkbTypes,
)

from qgis_helpers import RecordingFeedback, estimate_shift, fourier_shift, read_band, write_tif  # noqa: E402

pytestmark = pytest.mark.qgis

TRUE_SHIFT = (2.4, -1.7)  # content at reference pixel p appears at p + TRUE_SHIFT in the moving image
LANDSAT_B4 = "landsat8_sentinel2/landsat8/small_full_data_cloudy/l8_B4.tif"
QGIS_POINTS_HEADER = "mapX,mapY,sourceX,sourceY,enable,dX,dY,residual"


@pytest.fixture(scope="module")
def pair(shared_data, tmp_path_factory):
    src = shared_data / LANDSAT_B4
    if not src.exists():
        pytest.skip(f"{src} is absent from the shared data")
    image, gt, _ = read_band(src)
    y0, x0, size, margin = 40, 60, 448, 32
    block = image[y0:y0 + size, x0:x0 + size]
    ref = block[margin:-margin, margin:-margin]
    mov = fourier_shift(block, *TRUE_SHIFT)[margin:-margin, margin:-margin]
    grid = (gt[0] + (x0 + margin) * gt[1], gt[1], 0.0, gt[3] + (y0 + margin) * gt[5], 0.0, gt[5])
    folder = tmp_path_factory.mktemp("pair")
    far = (grid[0] + 1_000_000.0,) + grid[1:]  # 1000 km east: no overlap
    return {
        "reference": write_tif(folder / "l8_b4_reference.tif", ref.astype(np.float32), grid),
        "moving": write_tif(folder / "l8_b4_moving.tif", mov.astype(np.float32), grid),
        "far": write_tif(folder / "l8_b4_far.tif", mov.astype(np.float32), far),
        "grid": grid,
        "ref": ref,
        "mov": mov,
    }


def _run(params, feedback):
    import processing

    return processing.run("ufm:coregister", params, feedback=feedback)


def read_qgis_points(path):
    """Parse a .points file the way QGIS's georeferencer does (QgsGCPList::loadGcps): an optional
    ``#CRS: <wkt>`` line, a header line, then rows ``mapX,mapY,sourceX,sourceY[,enable,...]``
    (comma separated; tab in the old format). Returns (crs_text, header, rows as float arrays)."""
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    crs = None
    first = lines.pop(0)
    if "#CRS: " in first:
        crs = first.replace("#CRS: ", "")
        header = lines.pop(0)
    else:
        header = first
    rows = []
    for number, line in enumerate(lines, start=3):
        if not line.strip():
            continue
        cols = line.split(",") if "," in line else line.split("\t")
        assert len(cols) >= 4, f"QGIS rejects line {number}: malformed content ({line!r})"
        values = [float(c) for c in cols]
        enable = int(values[4]) if len(values) >= 5 else 1
        rows.append((values[0], values[1], values[2], values[3], enable))
    return crs, header, np.array(rows, dtype=np.float64)


def test_coregister_recovers_known_shift(plugin, use_engine, real_engine, pair, tmp_path):
    use_engine(real_engine)
    fb = RecordingFeedback()
    out = {k: str(tmp_path / f"aligned{ext}") for k, ext in
           (("OUTPUT", ".tif"), ("GCPS", "_gcps.gpkg"), ("POINTS", ".points"), ("REPORT", ".report.json"))}
    started = time.monotonic()
    res = _run({"MOVING": pair["moving"], "REFERENCE": pair["reference"], "MATCHER": "classical",
                "TRANSFORM": "shift", "RESAMPLING": "cubic", "TILE_SIZE": 128, "MAX_TILES": 16,
                "DEVICE": "cpu", **out}, fb)
    wall = time.monotonic() - started

    # --- the engine's summary and the report
    assert res["STATUS"] == "aligned", (res, fb.errors)
    assert res["TRANSFORM"] == "shift"
    assert res["N_GCPS"] >= 3
    assert res["RMSE_PX"] is not None and res["RMSE_PX"] < 0.25
    assert abs(res["SHIFT_X_PX"] - TRUE_SHIFT[0]) < 0.1 and abs(res["SHIFT_Y_PX"] - TRUE_SHIFT[1]) < 0.1, res
    for key in ("OUTPUT", "GCPS", "POINTS", "REPORT"):
        assert res[key] == out[key] and os.path.exists(out[key]), key
    with open(out["REPORT"], encoding="utf-8") as f:
        report = json.load(f)
    solution = report["solution"]["transform"]
    assert solution["kind"] == "shift"
    dx, dy = solution["shift"]
    assert abs(dx - TRUE_SHIFT[0]) < 0.1 and abs(dy - TRUE_SHIFT[1]) < 0.1, solution
    assert any(f"{res['N_GCPS']} GCPs" in i for i in fb.infos), fb.infos
    # --- the verdict, in the outputs and the log
    assert res["VERDICT"] == report["verdict"]["status"] == "aligned", report["verdict"]
    assert res["ALREADY_ALIGNED"] is False and res["APPLIED"] == "fitted"
    assert res["VERDICT_REASONS"] == "" and res["VERDICT_WARNINGS"] == ""
    assert any(i.startswith("ufm-coreg: verdict aligned, transform shift") for i in fb.infos), fb.infos
    assert "ufm-coreg: correction applied: the fitted shift" in fb.infos, fb.infos

    # --- progress arrived, never decreased, finished
    assert len(fb.values) >= 3 and fb.values[-1] == 100, fb.values
    assert all(b >= a for a, b in zip(fb.values, fb.values[1:])), fb.values

    # --- the aligned raster is aligned (independent phase correlation, not the engine's numbers)
    aligned, agt, _ = read_band(out["OUTPUT"])
    assert aligned.shape == pair["ref"].shape
    assert np.allclose(agt, pair["grid"]), "the output is on the reference grid"
    inner = (slice(16, -16), slice(16, -16))
    # phase correlation weighted to the geometric (low-frequency) shift: unweighted, it also sees
    # the cubic kernel's phase error near Nyquist (~0.1 px here though the fitted shift is exact)
    before = estimate_shift(pair["ref"][inner], pair["mov"][inner], lowpass_px=1.0)
    assert abs(before[0] - TRUE_SHIFT[0]) < 0.05 and abs(before[1] - TRUE_SHIFT[1]) < 0.05, before
    after = estimate_shift(pair["ref"][inner], aligned[inner], lowpass_px=1.0)
    assert np.hypot(*after) < 0.1, f"residual misalignment {after} px"
    assert np.isfinite(aligned[inner]).all()

    # --- the GCP layer
    layer = QgsVectorLayer(out["GCPS"], "gcps", "ogr")
    try:
        assert layer.isValid()
        assert QgsWkbTypes.geometryType(layer.wkbType()) == QgsWkbTypes.PointGeometry
        assert layer.featureCount() == res["N_GCPS"]
        names = set(layer.fields().names())
        assert {"residual_px", "confidence"} <= names, names
        assert layer.crs().authid() == "EPSG:32616", layer.crs().authid()
        residuals = [f["residual_px"] for f in layer.getFeatures()]
        assert max(residuals) < 0.5, residuals
        extent = layer.extent()
        gx, gy = pair["grid"][0], pair["grid"][3]
        assert gx <= extent.xMinimum() and extent.xMaximum() <= gx + 384 * 30
        assert gy - 384 * 30 <= extent.yMinimum() and extent.yMaximum() <= gy
    finally:
        del layer

    # --- the .points file, read as QGIS's georeferencer reads it
    crs_text, header, rows = read_qgis_points(out["POINTS"])
    assert header == QGIS_POINTS_HEADER
    assert crs_text is not None and QgsCoordinateReferenceSystem(crs_text).authid() == "EPSG:32616"
    assert len(rows) == res["N_GCPS"] and (rows[:, 4] == 1).all()
    # the moving raster is georeferenced, so the georeferencer takes sourceX/sourceY in the moving
    # layer's coordinates and turns them into pixels with its geotransform (QgsRasterChangeCoords);
    # mapX/mapY are the true positions (reference CRS). Both through the same grid ->
    # source pixel - map pixel must be the true displacement.
    g = pair["grid"]
    src_px = np.c_[(rows[:, 2] - g[0]) / g[1], (rows[:, 3] - g[3]) / g[5]]
    map_px = np.c_[(rows[:, 0] - g[0]) / g[1], (rows[:, 1] - g[3]) / g[5]]
    err = (src_px - map_px) - np.array(TRUE_SHIFT)
    if np.median(np.hypot(err[:, 0], err[:, 1])) >= 0.15:
        pixel_form = np.c_[rows[:, 2], -rows[:, 3]] - map_px - np.array(TRUE_SHIFT)
        hint = ""
        if np.median(np.hypot(pixel_form[:, 0], pixel_form[:, 1])) < 0.15:
            hint = ("the file holds pixel coordinates (col + 0.5, -(row + 0.5)), which QGIS's "
                    "georeferencer takes as map coordinates of a georeferenced raster: write "
                    "sourceX/sourceY in the moving raster's CRS (exports.write_points(..., "
                    "source_transform=<moving geotransform>)). ")
        pytest.fail(f"{hint}.points source - map pixel offsets {(src_px - map_px)[:3].tolist()}, "
                    f"expected {TRUE_SHIFT}")
    print(f"real engine run: {wall:.2f} s wall, {res['N_GCPS']} GCPs, RMSE {res['RMSE_PX']:.3f} px, "
          f"shift ({res['SHIFT_X_PX']:.3f}, {res['SHIFT_Y_PX']:.3f}), residual after {after}")


def test_no_overlap_is_a_processing_exception_with_the_engine_message(plugin, use_engine, real_engine,
                                                                      pair, tmp_path):
    use_engine(real_engine)
    fb = RecordingFeedback()
    with pytest.raises(QgsProcessingException) as info:
        _run({"MOVING": pair["far"], "REFERENCE": pair["reference"], "MATCHER": "classical",
              "OUTPUT": str(tmp_path / "a.tif"), "POINTS": str(tmp_path / "a.points")}, fb)
    message = str(info.value)
    assert "overlap" in message.lower(), message
    assert "ufm-coreg: error:" not in message and "Traceback" not in message, message
    assert "\n" not in message.strip(), message
    assert os.listdir(tmp_path) == [], os.listdir(tmp_path)


@pytest.fixture(scope="module")
def big_pair(shared_data, tmp_path_factory):
    """A larger pair (the Landsat band upsampled 3x: ~1900 x 1800 px) so that a run lasts long
    enough to be cancelled in the middle."""
    src = shared_data / LANDSAT_B4
    if not src.exists():
        pytest.skip(f"{src} is absent from the shared data")
    image, gt, _ = read_band(src)
    big = np.kron(image, np.ones((3, 3))).astype(np.float32)
    grid = (gt[0], gt[1] / 3, 0.0, gt[3], 0.0, gt[5] / 3)
    folder = tmp_path_factory.mktemp("big")
    return (write_tif(folder / "big_moving.tif", np.roll(big, (2, 3), axis=(0, 1)), grid),
            write_tif(folder / "big_reference.tif", big, grid))


def test_cancel_stops_the_real_engine_and_leaves_no_output(plugin, use_engine, real_engine, big_pair,
                                                          tmp_path):
    use_engine(real_engine)
    moving, reference = big_pair
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    fb = RecordingFeedback(cancel_after=1)
    started = time.monotonic()
    with pytest.raises(QgsProcessingException, match="Cancelled by the user"):
        _run({"MOVING": moving, "REFERENCE": reference, "MATCHER": "classical", "TRANSFORM": "shift",
              "TILE_SIZE": 64, "MAX_TILES": 400, "OUTPUT": str(out_dir / "aligned.tif"),
              "GCPS": str(out_dir / "gcps.gpkg"), "POINTS": str(out_dir / "gcps.points"),
              "REPORT": str(out_dir / "report.json")}, fb)
    elapsed = time.monotonic() - started
    assert len(fb.values) == 1, fb.values  # nothing relayed after the cancel
    # the engine was interrupted (exit 130), not left to finish
    assert "The ufm-coreg engine stopped (exit status 130)." in fb.infos, fb.infos
    assert os.listdir(out_dir) == [], os.listdir(out_dir)
    assert elapsed < 30, elapsed


# ---------------------------------------------------------------- the quality verdict (synthetic)

GRID = (500000.0, 30.0, 0.0, 4000000.0, 0.0, -30.0)


def smooth_field(size, seed, sigma_px=2.0):
    """A textured image: white noise low-passed with a Gaussian of ``sigma_px`` (periodic)."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((size, size))
    k = np.fft.fftfreq(size)
    gauss = np.exp(-2.0 * np.pi ** 2 * sigma_px ** 2 * (k[:, None] ** 2 + k[None, :] ** 2))
    field = np.real(np.fft.ifft2(np.fft.fft2(noise) * gauss))
    return ((field - field.min()) / np.ptp(field) * 1000.0 + 100.0).astype(np.float32)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synthetic")
    ref = smooth_field(256, seed=1)
    noise = np.random.default_rng(2).uniform(100.0, 1100.0, ref.shape).astype(np.float32)
    return {"reference": write_tif(folder / "texture_reference.tif", ref, GRID),
            "noise": write_tif(folder / "noise_moving.tif", noise, GRID), "ref": ref}


def test_refused_run_keeps_the_report_and_logs_why(plugin, use_engine, real_engine, synthetic, tmp_path):
    use_engine(real_engine)
    out = tmp_path / "out"
    out.mkdir()
    paths = {"OUTPUT": str(out / "aligned.tif"), "GCPS": str(out / "gcps.gpkg"),
             "POINTS": str(out / "gcps.points"), "REPORT": str(out / "run.report.json")}
    fb = RecordingFeedback()
    with pytest.raises(QgsProcessingException) as info:
        _run({"MOVING": synthetic["noise"], "REFERENCE": synthetic["reference"], "MATCHER": "classical",
              "TRANSFORM": "shift", "TILE_SIZE": 128, "MAX_TILES": 16, "DEVICE": "cpu", **paths}, fb)
    message = str(info.value)
    assert message.startswith("refused: "), message
    assert "\n" not in message.strip() and "ufm-coreg: error:" not in message, message

    # the evidence stays, nothing else was written
    assert sorted(os.listdir(out)) == ["run.report.json", "run.tiles.geojson"], os.listdir(out)
    with open(paths["REPORT"], encoding="utf-8") as f:
        report = json.load(f)
    verdict = report["verdict"]
    assert verdict["status"] == "refused" and verdict["reasons"], verdict
    assert verdict["reasons"][0] in message, (verdict["reasons"][0], message)
    with open(out / "run.tiles.geojson", encoding="utf-8") as f:
        tiles = json.load(f)
    assert tiles["type"] == "FeatureCollection" and len(tiles["features"]) >= 4, tiles

    # the log got the verdict, each reason and each suggestion
    assert any(i.startswith("ufm-coreg: verdict refused") for i in fb.infos), fb.infos
    assert any("no correction applied" in i for i in fb.infos), fb.infos
    from ufm_coreg_qgis.algorithm import dialog_words, verdict_text

    # each in the plugin's words where its code has them, else in the engine's (with the dialog's names)
    assert len(verdict["reason_codes"]) == len(verdict["reasons"]), verdict
    assert len(verdict["warning_codes"]) == len(verdict["warnings"]), verdict
    for reason, code in zip(verdict["reasons"], verdict["reason_codes"]):
        shown = verdict_text(code) or dialog_words(reason)
        assert "ufm-coreg: reason: " + shown in fb.infos, (reason, code, fb.infos)
    for warning, code in zip(verdict["warnings"], verdict["warning_codes"]):
        shown = verdict_text(code) or dialog_words(warning)
        assert any(w.endswith(shown) for w in fb.warnings), (warning, code, fb.warnings)
    assert verdict["suggestions"], verdict
    for suggestion in verdict["suggestions"]:
        assert "ufm-coreg: suggestion: " + dialog_words(suggestion) in fb.infos, (suggestion, fb.infos)
    assert f"Kept for inspection: {paths['REPORT']}" in fb.infos, fb.infos


def test_a_raster_matched_with_itself_is_already_aligned(plugin, use_engine, real_engine, synthetic,
                                                         tmp_path):
    use_engine(real_engine)
    fb = RecordingFeedback()
    output = tmp_path / "same.tif"
    res = _run({"MOVING": synthetic["reference"], "REFERENCE": synthetic["reference"],
                "MATCHER": "classical", "TRANSFORM": "shift", "TILE_SIZE": 128, "MAX_TILES": 16,
                "DEVICE": "cpu", "OUTPUT": str(output)}, fb)
    assert res["VERDICT"] == "aligned" and res["ALREADY_ALIGNED"] is True, res
    assert res["APPLIED"] == "identity", res
    assert res["VERDICT_REASONS"].startswith("already aligned"), res["VERDICT_REASONS"]
    assert any(i.startswith("ufm-coreg: verdict aligned") for i in fb.infos), fb.infos
    assert any(i.startswith("ufm-coreg: already aligned:") for i in fb.infos), fb.infos
    aligned, gt, _ = read_band(output)
    assert np.allclose(gt, GRID)
    assert np.abs(aligned - synthetic["ref"]).max() < 1e-3, "the identity leaves the pixels unchanged"


def test_quality_band_types_match_the_engine(real_engine):
    from ufm_coreg_qgis.algorithm import QA_TYPES

    proc = subprocess.run([real_engine, "coregister", "--help"], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr
    found = re.search(r"--moving-qa-type\s+\[([^\]]+)\]", proc.stdout)
    assert found, proc.stdout
    engine_types = [t.strip() for t in re.sub(r"\s+", "", found.group(1)).split("|")]
    assert [v for v, _ in QA_TYPES] == ["auto"] + engine_types
    for flag in ("--reference-qa-type", "--cloud-screen", "--strict"):
        assert flag in proc.stdout, flag


# ---------------------------------------------------------------- the advanced options, end to end

SYNTHETIC_SHIFT = (2.3, -1.6)


@pytest.fixture(scope="module")
def masked_pair(tmp_path_factory):
    """A textured reference, the moving image displaced by SYNTHETIC_SHIFT (same grid), and a mask
    of the moving image whose right half (columns 128-255) is 0 = masked."""
    folder = tmp_path_factory.mktemp("masked")
    ref = smooth_field(256, seed=1)
    mov = fourier_shift(ref, *SYNTHETIC_SHIFT).astype(np.float32)
    mask = np.ones(ref.shape, np.uint8)
    mask[:, 128:] = 0
    return {"reference": write_tif(folder / "texture_reference.tif", ref, GRID),
            "moving": write_tif(folder / "texture_moving.tif", mov, GRID),
            "mask": write_tif(folder / "moving_mask.tif", mask, GRID)}


def test_mask_and_advanced_options_reach_the_real_engine(plugin, use_engine, real_engine, masked_pair,
                                                         tmp_path):
    use_engine(real_engine)
    fb = RecordingFeedback()
    paths = {"OUTPUT": str(tmp_path / "aligned.tif"), "GCPS": str(tmp_path / "gcps.gpkg"),
             "REPORT": str(tmp_path / "run.report.json"), "TILE_MAP": str(tmp_path / "where.geojson")}
    res = _run({"MOVING": masked_pair["moving"], "REFERENCE": masked_pair["reference"],
                "MOVING_MASK": masked_pair["mask"], "MATCHER": "classical", "TRANSFORM": "shift",
                "TILE_SIZE": 128, "MAX_TILES": 16, "DEVICE": "cpu", "MAX_SHIFT": 8,
                "WORK_RESOLUTION": 30, "MIN_CORRECTION": 0.1, "MIN_QUALITY": "aligned-with-warnings",
                **paths}, fb)
    # half of the moving image is masked: fewer tie points, so warnings are allowed, not a refusal
    assert res["VERDICT"] in ("aligned", "aligned-with-warnings"), (res, fb.errors)
    assert abs(res["SHIFT_X_PX"] - SYNTHETIC_SHIFT[0]) < 0.1 and abs(res["SHIFT_Y_PX"] - SYNTHETIC_SHIFT[1]) < 0.1
    with open(paths["REPORT"], encoding="utf-8") as f:
        report = json.load(f)
    # the report records the mask: the file, its meaning and the share of the work grid it masks
    sources = report["masks"]["moving"]["sources"]
    assert [s["kind"] for s in sources] == ["mask file"], sources
    assert os.path.samefile(sources[0]["path"], masked_pair["mask"]), sources
    assert 0.45 < report["masks"]["moving"]["masked_fraction"] < 0.6, report["masks"]
    # the reference side has no mask file: at most the default cloud screen ran there
    assert all(src["kind"] == "cloud screen" for src in (report["masks"].get("reference") or {}).get("sources", []))
    config = report["config"]
    assert os.path.samefile(config["masks"]["moving_mask"], masked_pair["mask"])
    assert config["masks"]["reference_mask"] is None
    # the other options arrived as given (and the ones left empty kept the engine's defaults)
    assert config["matching"]["max_shift"] == 8 and config["input"]["work_resolution"] == 30
    assert config["quality"]["min_correction_px"] == 0.1
    assert config["quality"]["min_quality"] == "aligned-with-warnings" and config["quality"]["force"] is False
    assert config["masks"]["qa_classes"] == ["cloud", "cloud_shadow", "cirrus", "snow"]
    assert config["masks"]["cloud_screen"] == "auto"

    # no tie point on the masked half (x of the reference position < the grid's middle column)
    layer = QgsVectorLayer(paths["GCPS"], "gcps", "ogr")
    try:
        assert layer.isValid() and layer.featureCount() == res["N_GCPS"] > 0
        middle_x = GRID[0] + 128 * GRID[1]
        xs = [f.geometry().asPoint().x() for f in layer.getFeatures()]
        assert max(xs) < middle_x, (max(xs), middle_x)
    finally:
        del layer

    # the per-tile map went where it was asked, as a polygon layer QGIS reads
    assert res["TILE_MAP"] == paths["TILE_MAP"]
    tiles = QgsVectorLayer(paths["TILE_MAP"], "tiles", "ogr")
    try:
        assert tiles.isValid()
        assert QgsWkbTypes.geometryType(tiles.wkbType()) == QgsWkbTypes.PolygonGeometry
        kept = [f["n_kept"] for f in tiles.getFeatures()]
        assert any(k > 0 for k in kept) and any(k == 0 for k in kept), kept  # the masked half gave none
    finally:
        del tiles
    assert any(i.startswith("ufm-coreg: verdict ") for i in fb.infos), fb.infos


def test_force_writes_a_refused_result_and_still_fails(plugin, use_engine, real_engine, masked_pair,
                                                       tmp_path):
    """Two tiles give 8 tie points: a warning, which Strict turns into a refusal; Force writes the
    result anyway. The run fails (the engine exits 1), the files stay, the log says why."""
    use_engine(real_engine)
    fb = RecordingFeedback()
    paths = {"OUTPUT": str(tmp_path / "forced.tif"), "REPORT": str(tmp_path / "forced.report.json"),
             "POINTS": str(tmp_path / "forced.points")}
    with pytest.raises(QgsProcessingException) as info:
        _run({"MOVING": masked_pair["moving"], "REFERENCE": masked_pair["reference"],
              "MATCHER": "classical", "TRANSFORM": "shift", "TILE_SIZE": 128, "MAX_TILES": 2,
              "DEVICE": "cpu", "STRICT": True, "FORCE": True, **paths}, fb)
    message = str(info.value)
    assert message.startswith("refused: warnings are not accepted (--strict)"), message
    assert f"Force: the result was written anyway to {paths['OUTPUT']}" in message, message
    assert "exit status" not in message and "WARNING" not in message, message
    for path in paths.values():
        assert os.path.isfile(path), path
        assert f"Written because Force is set: {path}" in fb.infos, fb.infos
    with open(paths["REPORT"], encoding="utf-8") as f:
        report = json.load(f)
    assert report["verdict"]["status"] == "refused" and report["verdict"]["evidence"]["forced"] is True
    aligned, gt, _ = read_band(paths["OUTPUT"])
    assert np.allclose(gt, GRID) and np.isfinite(aligned).all()
    assert any("forced: the verdict is refused, but the fitted shift was applied" in w for w in fb.warnings), \
        fb.warnings
    assert not [i for i in fb.infos if "no correction applied" in i], fb.infos


def test_engine_choices_and_options_match_the_dialog(real_engine):
    """Every option the algorithm writes exists in the engine, with the same choices."""
    from ufm_coreg_qgis.algorithm import MATCHERS, MIN_QUALITIES, QA_CLASSES

    proc = subprocess.run([real_engine, "coregister", "--help"], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout

    def choices(flag):
        found = re.search(re.escape(flag) + r"\s+\[([^\]]+)\]", text)
        assert found, flag
        return [c.strip() for c in re.sub(r"\s+", "", found.group(1)).split("|")]

    assert choices("--matcher") == [v for v, _ in MATCHERS]
    assert sorted(choices("--min-quality")) == sorted(v for v, _ in MIN_QUALITIES)
    classes = re.search(r"--qa-classes LIST.*?\(([a-z_,]+);", text, re.S)
    assert classes, text
    assert classes.group(1).split(",") == [v for v, _ in QA_CLASSES]
    for flag in ("--moving-mask", "--reference-mask", "--moving-qa", "--reference-qa", "--qa-classes",
                 "--cloud-screen", "--min-quality", "--strict", "--force", "--min-correction",
                 "--tile-map", "--max-shift", "--work-resolution", "--tile-size", "--max-tiles", "--coarse-search",
                 "--rotation-search"):
        assert re.search(r"(?m)^\s+" + re.escape(flag) + r"\b", text), flag
    assert choices("--coarse-search") == ["auto", "off"]  # the dialog's "off" is the engine's
