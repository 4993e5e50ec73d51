"""coregister() end to end on synthetic pairs with a known warp: accuracy, report, solution,
apply_solution, --no-resample, other CRS/pixel size, failures without output, progress, executors."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import rasterio

from ufm_coreg.api import apply_solution, coregister
from ufm_coreg.demo import check_point_errors, make_demo_pair
from ufm_coreg.errors import CancelledError, InputError, NoOverlapError, TooFewGCPsError

FAST = dict(matcher="classical")


def _listing(folder):
    return sorted(os.listdir(folder))


@pytest.fixture(scope="module")
def aligned(demo_pair, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("out")
    mtimes = {p: os.stat(p).st_mtime_ns for p in (demo_pair.moving, demo_pair.reference)}
    res = coregister(demo_pair.moving, demo_pair.reference, output=out_dir / "aligned.tif", **FAST)
    return res, out_dir, mtimes


def test_demo_pair_is_aligned_to_a_small_fraction_of_a_pixel(demo_pair, aligned):
    res, out_dir, _ = aligned
    before = check_point_errors(demo_pair)
    after = check_point_errors(demo_pair, res.transform)
    assert before["rmse_px"] > 3.0
    assert after["rmse_px"] < 0.05 and after["max_px"] < 0.1
    assert res.status == "aligned" and res.transform.kind in ("affine", "poly2", "poly3", "tps")
    assert len(res.gcps) >= 50


def test_outputs_report_and_inputs_untouched(demo_pair, aligned):
    res, out_dir, mtimes = aligned
    assert _listing(out_dir) == ["aligned.gcps.gpkg", "aligned.points", "aligned.report.json", "aligned.tif"]  # no temporary file left
    assert res.outputs == {"raster": str(out_dir / "aligned.tif"), "report": str(out_dir / "aligned.report.json"),
                           "points": str(out_dir / "aligned.points"), "gcps": str(out_dir / "aligned.gcps.gpkg")}
    for p, t in mtimes.items():
        assert os.stat(p).st_mtime_ns == t
    with rasterio.open(out_dir / "aligned.tif") as o, rasterio.open(demo_pair.reference) as r:
        assert o.crs == r.crs and o.transform == r.transform and o.shape == r.shape
        assert o.dtypes == ("uint16",) and o.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
    rep = json.loads((out_dir / "aligned.report.json").read_text())
    assert rep["format"] == "ufm-coreg-report" and rep["status"] == "aligned"
    for key in ("inputs", "modalities", "work_grid", "matcher", "tiles", "gcps", "fit", "accuracy", "timings",
                "outputs", "verdict", "config", "solution"):
        assert key in rep, key
    assert rep["verdict"]["status"] == "aligned" and isinstance(rep["verdict"]["warnings"], list)
    assert rep["matcher"]["name"] == "classical"
    assert rep["modalities"]["moving"]["source"] == "guessed" and rep["modalities"]["moving"]["reason"]
    tiles = rep["tiles"]["items"]
    assert len(tiles) == rep["tiles"]["n_total"] and all("status" in t and "window" in t for t in tiles)
    assert sum(t["n_kept"] for t in tiles) == rep["gcps"]["n_final"] == len(res.gcps)
    names = [s["name"] for s in rep["gcps"]["stages"]]
    assert names[0] == "finite" and names[-1] == "model rejection"
    assert rep["fit"]["chosen"] == res.transform.kind and rep["fit"]["reason"]
    assert set(rep["fit"]["cv_rmse_px"]) >= {"shift", "affine"}
    acc = rep["accuracy"]
    assert 0 < acc["rmse_px"] < 1.0 and acc["rmse_map"] == pytest.approx(acc["rmse_px"] * 10.0)
    assert acc["ce90_px"] >= 0 and acc["max_px"] >= acc["rmse_px"] * 0.5
    # the demo moves content by S^-1 ≈ (-3.3, +2.6) px: the mean shift says so
    np.testing.assert_allclose(acc["mean_shift_px"], [-3.3, 2.6], atol=0.1)
    for phase in ("open", "plan", "match", "fit", "write", "total"):
        assert rep["timings"][phase] >= 0
    assert rep["solution"]["transform"]["kind"] == res.transform.kind
    assert res.summary()["n_gcps"] == len(res.gcps) and res.summary()["output"] == str(out_dir / "aligned.tif")


def test_apply_solution_reproduces_the_output_and_checks_the_grid(demo_pair, aligned, tmp_path, array_raster):
    res, out_dir, _ = aligned
    again = apply_solution(out_dir / "aligned.report.json", demo_pair.moving, tmp_path / "again.tif")
    with rasterio.open(again.output) as a, rasterio.open(out_dir / "aligned.tif") as b:
        np.testing.assert_array_equal(a.read(), b.read())
    other = array_raster("other.tif", np.ones((100, 100), "uint16"))
    with pytest.raises(InputError, match="not on the grid of the solution's moving raster"):
        apply_solution(out_dir / "aligned.report.json", other, tmp_path / "x.tif")
    assert not (tmp_path / "x.tif").exists()


def test_no_resample_keeps_pixels_and_corrects_the_geotransform(demo_pair, tmp_path):
    from ufm_coreg.geo.grid import pixel_to_map

    res = coregister(demo_pair.moving, demo_pair.reference, output=tmp_path / "nr.tif", no_resample=True,
                     transform="affine", format="GTiff", **FAST)
    with rasterio.open(tmp_path / "nr.tif") as o, rasterio.open(demo_pair.moving) as m, \
            rasterio.open(demo_pair.reference) as r:
        np.testing.assert_array_equal(o.read(), m.read())
        q = np.array([[50.0, 60.0], [400.0, 100.0], [256.0, 450.0]])
        got = pixel_to_map(tuple(o.transform)[:6], q)
        truth = pixel_to_map(tuple(r.transform)[:6], demo_pair.apply_S(q))  # q shows reference pixel S(q)
        assert np.abs(got - truth).max() < 0.05 * 10.0  # < 0.05 px at 10 m


def test_other_crs_and_pixel_size(tmp_path):
    """Moving in UTM 32N at 20 m with a 25 m (1.25 px) georeferencing error, reference UTM 33N at 10 m."""
    from pyproj import CRS, Transformer
    from ufm_coreg.geo.grid import north_up as from_origin  # rasterio's, without the deprecated Affine *

    from ufm_coreg.demo import DEMO_ORIGIN, texture, write_synthetic
    from ufm_coreg.geo.grid import map_to_pixel, pixel_to_map, transform_xy

    ref = tmp_path / "ref.tif"
    write_synthetic(ref, 512, 512, None, seed=5, noise=0.005)
    to32 = Transformer.from_crs(32633, 32632, always_xy=True)
    x0, y0 = to32.transform(DEMO_ORIGIN[0] + 400, DEMO_ORIGIN[1] - 400)
    true_t = from_origin(x0, y0, 20.0, 20.0)
    gx, gy = np.meshgrid(np.arange(200) + 0.5, np.arange(200) + 0.5)
    X32 = true_t.c + gx * 20.0
    Y32 = true_t.f - gy * 20.0
    X33, Y33 = Transformer.from_crs(32632, 32633, always_xy=True).transform(X32, Y32)
    # average the texture over the 20 m pixel (2×2 samples) so the coarser image is not aliased
    vals = np.zeros_like(X33)
    for dx in (-2.5, 2.5):
        for dy in (-2.5, 2.5):
            vals += texture(X33 + dx, Y33 + dy, seed=5) / 4
    data = np.clip(np.rint(vals * 20000 + 1000), 0, 65535).astype("uint16")
    wrong_t = from_origin(x0 + 25.0, y0, 20.0, 20.0)  # content appears 25 m east of where it is
    mov = tmp_path / "mov.tif"
    with rasterio.open(mov, "w", driver="GTiff", width=200, height=200, count=1, dtype="uint16", crs="EPSG:32632",
                       transform=wrong_t) as dst:
        dst.write(data, 1)
    res = coregister(str(mov), str(ref), output=tmp_path / "out.tif", tile_size=128, **FAST)
    grid = res.report["solution"]["work_grid"]
    assert grid["res"] == pytest.approx(20.0, rel=0.01)
    wt = tuple(grid["transform"])
    w32 = CRS.from_epsg(32632).to_wkt()
    # true T: work px -> true map (33N) -> 32N -> + 25 m east -> back to 33N -> work px
    q = np.stack(np.meshgrid(np.linspace(20, 100, 5), np.linspace(20, 100, 5)), -1).reshape(-1, 2)
    XY = transform_xy(grid["crs_wkt"], w32, pixel_to_map(wt, q))
    XY[:, 0] += 25.0
    t_true = map_to_pixel(wt, transform_xy(w32, grid["crs_wkt"], XY))
    err = np.hypot(*(res.transform(q) - t_true).T)
    assert np.abs(t_true - q).max() > 1.0  # the error to find is > 1 work px
    assert err.max() < 0.15, err
    with rasterio.open(tmp_path / "out.tif") as o, rasterio.open(ref) as r:
        assert o.crs == r.crs and o.res == r.res


def test_too_few_gcps_fails_without_output_unless_fallback(demo_pair, tmp_path):
    with pytest.raises(TooFewGCPsError, match="fewer than the 100000 required") as info:
        coregister(demo_pair.moving, demo_pair.reference, output=tmp_path / "o.tif", min_gcps=100000, **FAST)
    assert _listing(tmp_path) == []
    (code,) = info.value.result.report["verdict"]["reason_codes"]
    assert code["code"] == "too_few_gcps" and code["min_gcps"] == 100000 and 0 < code["n_gcps"] < 100000
    res = coregister(demo_pair.moving, demo_pair.reference, output=tmp_path / "o.tif", min_gcps=100000,
                     fallback="shift", **FAST)
    assert res.transform.kind == "shift" and res.report["fit"]["fallback_used"]
    codes = [c["code"] for c in res.report["verdict"]["warning_codes"]]
    assert codes.count("fallback_shift") == 1, codes
    np.testing.assert_allclose(res.transform.shift, [-3.3, 2.6], atol=0.3)


def test_unrelated_images_fail_with_too_few_gcps(tmp_path, array_raster):
    rng = np.random.default_rng(1)
    a = array_raster("a.tif", (rng.random((256, 256)) * 1000).astype("uint16"))
    b = array_raster("b.tif", (rng.random((256, 256)) * 1000).astype("uint16"))
    with pytest.raises(TooFewGCPsError) as info:
        coregister(a, b, output=tmp_path / "o.tif", **FAST)
    assert not (tmp_path / "o.tif").exists() and not (tmp_path / "o.report.json").exists()
    verdict = info.value.result.report["verdict"]
    assert verdict["status"] == "refused" and verdict["applied"] == "none"
    assert verdict["reason_codes"][0]["code"] in ("no_matches", "too_few_gcps", "few_independent_gcps"), verdict


def test_nan_inf_areas_are_ignored_and_all_nodata_overlap_is_an_error(demo_pair, tmp_path, array_raster):
    with rasterio.open(demo_pair.moving) as m, rasterio.open(demo_pair.reference) as r:
        mov = m.read(1).astype("float32")
        ref = r.read(1)
        t = m.transform
    mov[:, :200] = np.nan
    mov[300:, :] = np.inf
    p = array_raster("mov_nan.tif", mov, transform=t)
    res = coregister(p, demo_pair.reference, output=tmp_path / "o.tif", tile_size=256, tile_overlap=128,
                     transform="affine", **FAST)
    assert res.gcps.mov_xy[:, 0].min() > 195 and res.gcps.mov_xy[:, 1].max() < 305
    q = np.stack(np.meshgrid(np.linspace(220, 490, 6), np.linspace(20, 280, 6)), -1).reshape(-1, 2)
    err = np.hypot(*(demo_pair.apply_S(res.transform(q)) - q).T)  # inside the valid area
    assert err.max() < 0.2, (res.transform.kind, err.max())
    with rasterio.open(tmp_path / "o.tif") as o:
        assert not o.dataset_mask()[:, :190].any()  # invalid moving pixels stay invalid
    empty = array_raster("empty.tif", np.zeros_like(ref), transform=t, nodata=0)
    with pytest.raises(NoOverlapError, match="holds no pixel valid in both"):
        coregister(empty, demo_pair.reference, output=tmp_path / "e.tif", **FAST)
    assert not (tmp_path / "e.tif").exists()


class _Recorder:
    def __init__(self, cancel_after=None):
        self.values, self.messages, self.cancel_after = [], [], cancel_after

    def progress(self, f, m=None):
        self.values.append(f)

    def info(self, m):
        self.messages.append(m)

    def warning(self, m):
        self.messages.append(m)

    def is_cancelled(self):
        return self.cancel_after is not None and len(self.values) >= self.cancel_after


def test_progress_is_monotonic_and_cancellation_leaves_nothing(demo_pair, tmp_path):
    rec = _Recorder()
    coregister(demo_pair.moving, demo_pair.reference, output=tmp_path / "a.tif", progress=rec, tile_size=256,
               batch_size=1, **FAST)
    assert rec.values[-1] == 1.0 and all(b >= a for a, b in zip(rec.values, rec.values[1:]))
    assert any("matcher: classical" in m for m in rec.messages)
    for n in (3, len(rec.values) - 2):  # cancel while matching, then while writing
        folder = tmp_path / f"c{n}"
        folder.mkdir()
        with pytest.raises(CancelledError):
            coregister(demo_pair.moving, demo_pair.reference, output=folder / "a.tif", progress=_Recorder(n),
                       tile_size=256, batch_size=1, **FAST)
        assert _listing(folder) == []


def test_local_pool_executor_gives_the_in_process_result(demo_pair, aligned, tmp_path):
    from ufm_coreg.execute import LocalPoolExecutor

    res, _, _ = aligned
    with LocalPoolExecutor(2) as ex:
        pooled = coregister(demo_pair.moving, demo_pair.reference, executor=ex, **FAST)
    assert pooled.report["matcher"]["executor"] == "local-pool"
    assert pooled.transform.kind == res.transform.kind
    q = np.array([[10.0, 10.0], [500.0, 300.0]])
    np.testing.assert_allclose(pooled.transform(q), res.transform(q), atol=1e-9)
    assert pooled.outputs == {}  # no output asked, none written


def test_given_modalities_and_band_choice_are_reported(demo_pair, tmp_path):
    res = coregister(demo_pair.moving, demo_pair.reference, moving_modality="nir", reference_modality="optical",
                     max_tiles=2, **FAST)
    mods = res.report["modalities"]
    assert mods["moving"] == {"modality": "nir", "source": "given", "reason": "set by the user"}
    assert res.report["inputs"]["moving"]["bands"] == [1]
    assert res.report["tiles"]["n_selected"] == 1  # a 512 grid holds one 512 tile


def test_exports_carry_moving_native_pixels_and_true_map_positions(demo_pair, tmp_path):
    """GCP moving pixel = native pixel of the apparent position of mov_xy; map = true position of ref_xy
    (.points, .csv). The VRT carries GCPs sampled from the applied transform for gdalwarp: one affine,
    the truth to a fraction of a pixel."""
    from ufm_coreg.geo import exports
    from ufm_coreg.geo.grid import pixel_to_map

    paths = {k: tmp_path / n for k, n in (("points", "g.points"), ("gcps", "g.gpkg"), ("gcp_csv", "g.csv"),
                                          ("vrt", "g.vrt"))}
    res = coregister(demo_pair.moving, demo_pair.reference, output=tmp_path / "a.tif", transform="affine",
                     **{k: str(v) for k, v in paths.items()}, **FAST)
    assert _listing(tmp_path) == sorted(["a.tif", "a.report.json", "g.points", "g.gpkg", "g.csv", "g.vrt"])
    n = len(res.gcps)
    with rasterio.open(demo_pair.reference) as r:
        ref_t = r.transform
    # the matched GCPs: truth = moving pixel centre q shows the content of reference pixel S(q)
    mov_pixel, map_xy, enabled, _ = exports.read_points(paths["points"], source_transform=ref_t)
    assert len(mov_pixel) == n
    err_px = np.hypot(*(map_xy - pixel_to_map(tuple(ref_t)[:6], demo_pair.apply_S(mov_pixel))).T) / 10.0
    assert np.median(err_px) < 0.5 and np.percentile(err_px, 90) < 1.0  # single GCPs: matcher noise
    # the VRT: a lattice sampled from the applied affine (moving pixel = T(true position)), the truth
    # to a fraction of a pixel
    from ufm_coreg.geo.grid import map_to_pixel
    from ufm_coreg.geo.report import load_solution

    sol = load_solution(res.report)
    with rasterio.open(paths["vrt"]) as v:
        gcps, crs = v.gcps
        assert len(gcps) == 121 and crs is not None
        px = np.array([[g.col, g.row] for g in gcps])  # GDAL corner convention (col + 0.5)
        xy = np.array([[g.x, g.y] for g in gcps])
    A = np.linalg.lstsq(np.c_[px, np.ones(len(px))], xy, rcond=None)[0]
    assert np.abs(np.c_[px, np.ones(len(px))] @ A - xy).max() < 1e-4
    lattice_err = np.hypot(*(xy - pixel_to_map(tuple(ref_t)[:6], demo_pair.apply_S(px - 0.5))).T) / 10.0
    assert np.median(lattice_err) < 0.1 and lattice_err.max() < 0.3
    W = tuple(sol.work_grid.transform)[:6]
    moved = map_to_pixel(tuple(sol.moving_grid.transform)[:6], pixel_to_map(W, sol.T()(map_to_pixel(W, xy))))
    np.testing.assert_allclose(moved, px - 0.5, atol=1e-6)
    header = paths["gcp_csv"].read_text().splitlines()[0].split(",")
    assert {"mov_col", "mov_row", "map_x", "map_y", "confidence", "tile_id"} <= set(header)
    assert len(paths["gcp_csv"].read_text().splitlines()) == n + 1
    assert res.report["outputs"]["vrt"] == str(paths["vrt"])


def test_moving_in_geographic_coordinates(demo_pair, tmp_path):
    """The moving raster reprojected to EPSG:4326 (another CRS, pixel size and grid): the work grid is
    then not the reference grid, so T is converted to reference pixels before the check."""
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    from ufm_coreg.geo.grid import map_to_pixel, pixel_to_map

    mov = tmp_path / "mov4326.tif"
    with rasterio.open(demo_pair.moving) as src:
        t, w, h = calculate_default_transform(src.crs, "EPSG:4326", src.width, src.height, *src.bounds)
        prof = src.profile
        prof.update(crs="EPSG:4326", transform=t, width=w, height=h, nodata=0)
        with rasterio.open(mov, "w", **prof) as dst:
            reproject(rasterio.band(src, 1), rasterio.band(dst, 1), resampling=Resampling.cubic, dst_nodata=0)
    res = coregister(str(mov), demo_pair.reference, output=tmp_path / "a.tif", **FAST)
    wg = res.report["solution"]["work_grid"]
    assert wg["res"] > 10.0 and "moving" in res.report["work_grid"]["resolution_source"]
    with rasterio.open(demo_pair.reference) as r:
        rt = tuple(r.transform)[:6]
    wt = wg["transform"]

    def in_reference_pixels(q):
        return map_to_pixel(rt, pixel_to_map(wt, res.transform(map_to_pixel(wt, pixel_to_map(rt, q)))))

    after = check_point_errors(demo_pair, in_reference_pixels)
    assert after["rmse_px"] < 0.05, after
    with rasterio.open(tmp_path / "a.tif") as o:
        assert o.crs.to_epsg() == 32633 and tuple(o.transform)[:6] == rt


def test_ufm_in_the_engine_uses_the_scene_lattice(demo_pair, tmp_path):
    """The engine's UFM tiles run the scene preset: re-matched every 24 px at most (guided.SCENE_STEP,
    set from the tile plan by guided.scene_guided_step), not at the pair-level default of 16 px, every
    tile match kept (verify_px None), no second hypothesis, no fine pass and no scale hypothesis a
    tile; the report records the preset; the demo pair is still aligned."""
    from ufm_coreg.matching.guided import SCENE_STEP, STEP, scene_guided_step
    from ufm_coreg.model.weights import default_weights_available

    if not default_weights_available():
        pytest.skip("no default UFM weights installed")
    assert STEP == 16 < SCENE_STEP == 24
    res = coregister(demo_pair.moving, demo_pair.reference, output=tmp_path / "u.tif", matcher="ufm")
    preset = res.report["matcher"]["options"]["preset"]
    tiles, fit = res.report["tiles"], res.report["config"]["fit"]
    assert preset.guided_step == SCENE_STEP == scene_guided_step(tiles["n_selected"], tiles["tile_size"],
                                                                 fit["max_points"], preset.guided_template)
    # the pair-level verification against one homography is off on scene tiles, and so are the hypotheses
    assert preset.verify_px is None and preset.structural_hypothesis is None
    assert preset.scale_hypothesis is None and preset.fine_template is None and preset.recheck is None
    assert not preset.crop_to_valid
    assert res.status == "aligned" and check_point_errors(demo_pair, res.transform)["rmse_px"] < 0.3
