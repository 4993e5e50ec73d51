"""Plots in ufm_coreg.viz: each returns a Figure with the expected artists and writes a PNG.

Small synthetic rasters only (< 1 s each); the decimation test writes one 1500×1200 raster.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")
rasterio = pytest.importorskip("rasterio")
from affine import Affine  # noqa: E402

from ufm_coreg import viz  # noqa: E402
from ufm_coreg.viz._base import _stretch  # noqa: E402
from ufm_coreg.errors import InputError  # noqa: E402
from ufm_coreg.geo.gcps import GCPSet  # noqa: E402
from ufm_coreg.matching.base import MatchResult  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def from_origin(west, north, xsize, ysize):
    return Affine(xsize, 0.0, west, 0.0, -ysize, north)


def _write(path, arr, transform=None, crs="EPSG:32633", nodata=None):
    arr = np.asarray(arr, dtype="float32")
    if arr.ndim == 2:
        arr = arr[None]
    prof = dict(driver="GTiff", width=arr.shape[2], height=arr.shape[1], count=arr.shape[0],
                dtype="float32", crs=crs, transform=transform or from_origin(500000, 4000000, 10, 10))
    if nodata is not None:
        prof["nodata"] = nodata
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(arr)
    return path


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(h, w))
    for _ in range(3):  # cheap blur, no scipy needed
        a = (a + np.roll(a, 1, 0) + np.roll(a, 1, 1) + np.roll(a, -1, 0) + np.roll(a, -1, 1)) / 5
    return a


def _assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 1000
    from PIL import Image

    with Image.open(path) as im:
        assert im.size[0] > 100 and im.size[1] > 100


@pytest.fixture()
def pair(tmp_path):
    """Reference 64×80, moving = same content displaced by (+3, -2) px, aligned = the reference."""
    base = _texture(80, 100)
    ref = base[8:72, 8:88]
    mov = base[8 - 2:72 - 2, 8 + 3:88 + 3]
    return (_write(tmp_path / "ref.tif", ref), _write(tmp_path / "mov.tif", mov),
            _write(tmp_path / "ali.tif", ref), ref, mov)


def test_import_does_not_load_matplotlib():
    code = "import sys, ufm_coreg.viz; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_overlay_before_after_all_modes(pair, tmp_path):
    ref_p, mov_p, ali_p, ref, mov = pair
    fig = viz.plot_overlay(ref_p, mov_p, ali_p, mode=["checkerboard", "swipe", "blend"],
                           path=tmp_path / "o.png")
    axes = [ax for ax in fig.axes if ax.images]
    assert len(axes) == 6
    titles = [ax.get_title() for ax in axes]
    assert sum("before" in t for t in titles) == 3 and sum("after" in t for t in titles) == 3
    assert all(ax.get_xlabel() == "column (px)" for ax in axes)
    # swipe panels carry the red divider line at half the width
    swipe = [ax for ax in axes if "(swipe)" in ax.get_title()]
    assert all(len(ax.lines) == 1 for ax in swipe)
    assert swipe[0].lines[0].get_xdata()[0] == pytest.approx(0.5 * 80 - 0.5)
    # the 'after' blend of two identical images is grey: R == G == B everywhere
    blend_after = [ax for ax in axes if "after" in ax.get_title() and "blend" in ax.get_title()][0]
    rgb = np.asarray(blend_after.images[0].get_array())
    assert rgb.shape == (64, 80, 3)
    np.testing.assert_allclose(rgb[..., 0], rgb[..., 1], atol=1e-6)
    blend_before = [ax for ax in axes if "before" in ax.get_title() and "blend" in ax.get_title()][0]
    assert np.abs(np.asarray(blend_before.images[0].get_array())[..., 0] -
                  np.asarray(blend_before.images[0].get_array())[..., 1]).mean() > 0.05
    _assert_png(tmp_path / "o.png")


def test_overlay_window_zooms_at_full_resolution(pair):
    ref_p, mov_p, _, ref, _ = pair
    fig = viz.plot_overlay(ref_p, mov_p, mode="blend", window=(10, 5, 30, 20), stretch="linear")
    im = fig.axes[0].images[0]
    assert np.asarray(im.get_array()).shape == (20, 30, 3)
    assert im.get_extent() == pytest.approx((9.5, 39.5, 24.5, 4.5))  # axes in the full grid's pixels
    g = np.asarray(im.get_array())[..., 1]  # green = the reference, stretched within the window
    np.testing.assert_allclose(g, _stretch(ref[5:25, 10:40]), atol=1e-6)
    with pytest.raises(InputError, match="outside"):
        viz.plot_overlay(ref_p, mov_p, window=(500, 500, 10, 10))


def test_checkerboard_alternates_sources():
    ramp = np.tile(np.arange(40, dtype=float), (40, 1))
    ref, mov = ramp, ramp[:, ::-1].copy()  # opposite gradients: each square shows its source
    fig = viz.plot_overlay(ref, mov, mode="checkerboard", n_checks=4, stretch="linear")
    g = np.asarray(fig.axes[0].images[0].get_array())[..., 2]  # blue: untinted in both sources
    sr, sm = _stretch(ref), _stretch(mov)
    # squares of 10 px: (row 5, col 5) and (15, 15) from the reference, (5, 15) and (15, 5) moving
    assert g[5, 5] == pytest.approx(sr[5, 5]) and g[15, 15] == pytest.approx(sr[15, 15])
    assert g[5, 15] == pytest.approx(sm[5, 15]) and g[15, 5] == pytest.approx(sm[15, 5])
    assert g[5, 5] < 0.2 and g[5, 15] > 0.5


def test_equalize_removes_radiometric_differences():
    """Another gamma/gain of the same scene: after rank equalisation the blend is grey (R == G)."""
    ref = _texture(40, 50, seed=5)
    other = 3.0 * (ref - ref.min()) ** 1.6 + 7.0  # monotonic: same ranks
    fig = viz.plot_overlay(ref, other, mode="blend")
    rgb = np.asarray(fig.axes[0].images[0].get_array())
    np.testing.assert_allclose(rgb[..., 0], rgb[..., 1], atol=1e-12)
    lin = np.asarray(viz.plot_overlay(ref, other, mode="blend", stretch="linear").axes[0].images[0].get_array())
    assert np.abs(lin[..., 0] - lin[..., 1]).max() > 0.05  # the linear stretch keeps the difference
    with pytest.raises(ValueError, match="stretch"):
        viz.plot_overlay(ref, other, stretch="log")


def test_read_display_decimates_and_warps(tmp_path):
    big = _write(tmp_path / "big.tif", np.arange(1200 * 1500, dtype="float32").reshape(1200, 1500) % 97)
    a, scale = viz.read_display(big, max_size=150)
    assert max(a.shape) <= 150 and scale == pytest.approx(10.0)
    # a moving raster whose georeferencing is 10 px (100 m) further east, read onto the reference
    # grid: its content appears 10 columns to the right
    content = _texture(50, 60, seed=3)
    ref = _write(tmp_path / "r.tif", content)
    east = _write(tmp_path / "e.tif", content, transform=from_origin(500000 + 100, 4000000, 10, 10))
    grid = viz.DisplayGrid.from_raster(ref)
    on_ref, s = viz.read_display(east, grid=grid)
    assert s == 1.0 and on_ref.shape == (50, 60)
    np.testing.assert_allclose(on_ref[:, 10:], content[:, :-10], atol=1e-5)
    assert np.isnan(on_ref[:, :10]).all()  # outside the moving footprint


def test_read_display_errors(tmp_path):
    p = _write(tmp_path / "one.tif", np.ones((20, 20)))
    with pytest.raises(InputError, match="band"):
        viz.read_display(p, band=2)
    with pytest.raises(InputError, match="does not exist"):
        viz.read_display(tmp_path / "missing.tif")


def test_matches_lines_and_colours(pair, tmp_path):
    ref_p, mov_p, *_ = pair
    rng = np.random.default_rng(1)
    k1 = rng.uniform(0, 60, size=(50, 2))
    k0 = k1 + [3.0, -2.0]
    conf = rng.uniform(0, 1, 50)
    fig = viz.plot_matches(mov_p, ref_p, MatchResult(k0, k1, conf), max_lines=20, path=tmp_path / "m.png")
    ax = fig.axes[0]
    lc = ax.collections[0]
    segs = lc.get_segments()
    assert len(segs) == 20
    assert "20 of 50 matches" in ax.get_title()
    # each line runs from a keypoint in image0 to its partner in image1, shifted by image0's width + gap
    starts = np.array([s[0] for s in segs])
    ends = np.array([s[1] for s in segs])
    idx = [int(np.argmin(np.linalg.norm(k0 - p, axis=1))) for p in starts]
    np.testing.assert_allclose(starts, k0[idx])
    off = ends - k1[idx]
    np.testing.assert_allclose(off[:, 1], 0.0, atol=1e-9)
    assert np.allclose(off[:, 0], off[0, 0]) and off[0, 0] > 80
    np.testing.assert_allclose(lc.get_array(), conf[idx])
    assert any(a.get_ylabel() == "match confidence" for a in fig.axes)  # colour bar
    _assert_png(tmp_path / "m.png")
    # a GCPSet draws all its points: moving (mov_xy) left, reference (ref_xy) right
    g = GCPSet(k1[:7], k0[:7], conf[:7])
    fig2 = viz.plot_matches(mov_p, ref_p, g)
    assert len(fig2.axes[0].collections[0].get_segments()) == 7
    with pytest.raises(ValueError, match="differ in length"):
        viz.plot_matches(mov_p, ref_p, k0, k1[:3])


def test_residuals_quiver_matches_transform(pair, tmp_path):
    from ufm_coreg.geo.transforms import fit_transform

    ref_p, *_ = pair
    rng = np.random.default_rng(2)
    ref_xy = rng.uniform(0, 60, size=(40, 2))
    mov_xy = ref_xy + [3.0, -2.0] + rng.normal(scale=0.2, size=(40, 2))
    inl = np.ones(40, bool)
    inl[:4] = False
    T = fit_transform("shift", ref_xy[inl], mov_xy[inl])
    grid = viz.DisplayGrid.from_raster(ref_p)
    fig = viz.plot_residuals(GCPSet(ref_xy, mov_xy), T, inliers=inl, background=ref_p, grid=grid,
                             path=tmp_path / "r.png")
    ax = fig.axes[0]
    from matplotlib.quiver import Quiver

    q = [c for c in ax.collections if isinstance(c, Quiver)][0]
    assert len(q.U) == 36
    want = T(ref_xy[inl]) - mov_xy[inl]
    np.testing.assert_allclose(q.U, want[:, 0])
    np.testing.assert_allclose(q.V, want[:, 1])
    assert "36 GCPs" in ax.get_title() and "RMS" in ax.get_title()
    assert ax.get_xlabel() == "work-grid column (px)"
    assert any("(px)" in a.get_ylabel() for a in fig.axes[1:])  # colour bar in px
    assert any("rejected (4)" == t.get_text() for t in ax.get_legend().get_texts())
    _assert_png(tmp_path / "r.png")
    # the transform's dict and explicit residuals give the same arrows; no transform = displacements
    q2 = viz.plot_residuals((ref_xy, mov_xy), T.to_dict()).axes[0].collections[0]
    np.testing.assert_allclose(q2.U, (T(ref_xy) - mov_xy)[:, 0])
    q3 = viz.plot_residuals({"ref_xy": ref_xy, "mov_xy": mov_xy}).axes[0]
    np.testing.assert_allclose(q3.collections[0].V, (mov_xy - ref_xy)[:, 1])
    assert "displacement" in q3.get_title()


def test_tile_map_statuses(tmp_path):
    """Tile rows as api.coregister writes them (report["tiles"]["items"]) plus other window spellings."""
    items = [
        {"id": 0, "window": {"col": 0, "row": 0, "width": 32, "height": 32}, "status": "matched",
         "n_matches": 15, "n_kept": 12},
        {"id": 1, "window": {"col": 32, "row": 0, "width": 32, "height": 32}, "status": "matched",
         "n_matches": 9, "n_kept": 9},
        {"id": 2, "window": [0, 32, 32, 32], "status": "matched", "n_matches": 4, "n_kept": 0},
        {"id": 3, "col_off": 32, "row_off": 32, "width": 32, "height": 32,
         "status": "skipped: 12% valid, below min_valid 50%", "n_matches": 0, "n_kept": 0},
        {"id": 4, "window": {"col": 64, "row": 0, "width": 32, "height": 64}, "status": "something new"},
    ]
    report = {"tiles": {"n_total": 5, "n_selected": 4, "items": items}}
    fig = viz.plot_tile_map(report, path=tmp_path / "t.png")
    ax = fig.axes[0]
    from matplotlib.patches import Rectangle

    rects = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert len(rects) == 5
    assert rects[0].get_facecolor()[:3] == pytest.approx(
        tuple(int(viz.TILE_STATUS_COLOURS["ok"][i:i + 2], 16) / 255 for i in (1, 3, 5)))
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["matched, GCPs kept (2)", "matched, all GCPs filtered out (1)",
                      "skipped: too little valid data (1)", "something new (1)"]
    # numbers = GCPs kept per tile (n_kept); tile 4 has no count
    assert sorted(t.get_text() for t in ax.texts) == ["0", "0", "12", "9"]
    assert "2 of 5 gave GCPs" in ax.get_title()
    assert ax.get_xlim() == (-0.5, 95.5)
    _assert_png(tmp_path / "t.png")
    with pytest.raises(InputError, match="window"):
        viz.plot_tile_map([{"status": "ok"}])
    with pytest.raises(InputError, match="tiles"):
        viz.plot_tile_map({"status": "aligned"})


def test_mma_curves(tmp_path):
    flat = {"ufm": [0.2, 0.5, 0.8], "sift": {"thresholds": [1, 2, 3], "mma": [0.1, 0.2, 0.3]}}
    fig = viz.plot_mma(flat, thresholds=[1, 2, 3], path=tmp_path / "mma.png")
    ax = fig.axes[0]
    assert len(ax.lines) == 2
    np.testing.assert_allclose(ax.lines[1].get_ydata(), [0.1, 0.2, 0.3])
    assert ax.get_xlabel() == "threshold (px)" and "MMA" in ax.get_ylabel()
    _assert_png(tmp_path / "mma.png")
    nested = {"Optical-SAR": flat, "Optical-Infrared": {"ufm": [0.3, 0.6, 0.9]}}
    fig2 = viz.plot_mma(nested, thresholds=[1, 2, 3])
    vis = [a for a in fig2.axes if a.get_visible()]
    assert [a.get_title() for a in vis] == ["Optical-SAR", "Optical-Infrared"]
    assert [len(a.lines) for a in vis] == [2, 1]
    with pytest.raises(ValueError, match="thresholds"):
        viz.plot_mma({"ufm": [0.1, 0.2]}, thresholds=[1, 2, 3])


def test_mma_from_evaluate_results():
    """The dict ufm_coreg.eval.runner.evaluate returns: summary[matcher][set][category]."""
    agg = lambda v, n: {"mma": [v, 2 * v, 3 * v], "n_pairs": n}  # noqa: E731
    results = {
        "config": {"mma_thresholds_px": [1, 5, 10]},
        "summary": {
            "ufm": {"srif": {"Optical-SAR": agg(0.2, 4), "Nighttime": agg(0.3, 2), "overall": agg(0.25, 6)}},
            "sift": {"srif": {"Optical-SAR": agg(0.1, 4), "overall": agg(0.1, 4)},
                     "other": {"x": agg(0.3, 1), "overall": agg(0.3, 1)}},
        },
    }
    fig = viz.plot_mma(results)
    vis = [a for a in fig.axes if a.get_visible()]
    assert [a.get_title() for a in vis] == ["Optical-SAR", "Nighttime", "overall"]
    assert [ln.get_label() for ln in vis[0].lines] == ["ufm (n=4)", "sift (n=4)"]
    assert [ln.get_label() for ln in vis[1].lines] == ["ufm (n=2)"]
    np.testing.assert_allclose(vis[0].lines[0].get_xdata(), [1, 5, 10])
    np.testing.assert_allclose(vis[2].lines[0].get_ydata(), [0.25, 0.5, 0.75])
    assert "srif" in fig.get_suptitle()
    one = [a for a in viz.plot_mma(results, set_name="other").axes if a.get_visible()]
    assert [a.get_title() for a in one] == ["x"] and len(one[0].lines) == 1  # no duplicate "overall"
    with pytest.raises(ValueError, match="no evaluation set"):
        viz.plot_mma(results, set_name="nope")


def _report(ref_p, mov_p, ali_p):
    """A report shaped like the one api.coregister writes (only the keys the summary reads)."""
    with rasterio.open(ref_p) as src:
        grid = {"crs_wkt": src.crs.to_wkt(), "transform": list(src.transform)[:6],
                "width": src.width, "height": src.height, "res": 10.0, "crs": "EPSG:32633"}
    return {
        "format": "ufm-coreg-report", "status": "aligned",
        "inputs": {"moving": {"path": str(mov_p), "bands": [1]}, "reference": {"path": str(ref_p), "bands": [1]}},
        "work_grid": grid,
        "matcher": {"name": "classical"},
        "tiles": {"n_total": 2, "items": [
            {"id": 0, "window": {"col": 0, "row": 0, "width": 40, "height": 64}, "status": "matched",
             "n_matches": 11, "n_kept": 10},
            {"id": 1, "window": {"col": 40, "row": 0, "width": 40, "height": 64}, "status": "no matches",
             "n_matches": 0, "n_kept": 0}]},
        "gcps": {"n_raw": 14, "n_after_filters": 12, "n_final": 12, "stages": []},
        "fit": {"chosen": "shift"},
        "accuracy": {"n_gcps": 12, "rmse_px": 0.12, "ce90_px": 0.2, "mean_shift_px": [3.0, -2.0]},
        "outputs": {"raster": {"path": str(ali_p)}},
        "verdict": {"status": "aligned", "warnings": []},
        "solution": {"transform": {"kind": "shift", "shift": [3.0, -2.0]}},
    }


def test_summary_figure_from_report(pair, tmp_path):
    ref_p, mov_p, ali_p, *_ = pair
    rng = np.random.default_rng(4)
    ref_xy = rng.uniform(0, 60, size=(12, 2))
    mov_xy = ref_xy + [3.0, -2.0] + rng.normal(scale=0.1, size=(12, 2))
    rep = _report(ref_p, mov_p, ali_p)
    # the report holds GCP counts only: without the GCPs the residual panel says so
    fig = viz.summary_figure(rep, tmp_path / "s.png")
    sup = fig.get_suptitle()
    for part in ("status aligned", "verdict aligned", "matcher classical", "transform shift", "GCPs 12",
                 "RMSE 0.120 px", "mean shift (+3.00, -2.00) px"):
        assert part in sup
    titles = [a.get_title() for a in fig.axes]
    assert any(t.startswith("before") for t in titles) and any(t.startswith("after") for t in titles)
    assert any("1 of 2 gave GCPs" in t for t in titles)
    assert any("no GCP coordinates" in t.get_text() for a in fig.axes for t in a.texts)
    _assert_png(tmp_path / "s.png")

    class Result:  # what a CoregResult offers: report, gcps, transform, output
        report = rep
        gcps = GCPSet(ref_xy, mov_xy)
        transform = None
        output = str(ali_p)

    fig = viz.summary_figure(Result(), tmp_path / "s2.png")
    res_ax = [a for a in fig.axes if "12 GCPs" in a.get_title()][0]
    # the transform comes from the report's solution when the result has none
    np.testing.assert_allclose(res_ax.collections[0].U, (ref_xy + [3.0, -2.0] - mov_xy)[:, 0])
    _assert_png(tmp_path / "s2.png")
    jp = tmp_path / "s.report.json"
    jp.write_text(json.dumps(rep))
    assert "status aligned" in viz.summary_figure(jp).get_suptitle()


def test_summary_figure_missing_inputs_says_so():
    fig = viz.summary_figure({"status": "failed", "inputs": {"moving": {"path": "/nope/a.tif"}}})
    texts = [t.get_text() for a in fig.axes for t in a.texts]
    assert any("not found" in t for t in texts)
    assert any("no GCP coordinates" in t for t in texts) and any("no tiles" in t for t in texts)
    assert "status failed" in fig.get_suptitle()
    with pytest.raises(InputError):
        viz.summary_figure(42)


def test_training_log(tmp_path):
    """Records as ufm-coreg train/finetune write them into OUT/log.jsonl (validation in percent)."""
    recs = [{"event": "val", "step": 0, "n_pairs": 3, "mma@1": 0.0, "mma@3": 10.0, "mma@5": 20.0}]
    recs += [{"event": "train", "step": s, "loss": 10 - s, "loss_c": 8 - s, "loss_f": 2.0} for s in (1, 5, 10)]
    recs += [{"event": "val", "step": 10, "n_pairs": 3, "mma@1": 20.0, "mma@3": 40.0, "mma@5": 64.3},
             {"event": "export", "path": "x.pt", "sha256": "0"}]
    (tmp_path / "log.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    fig = viz.plot_training_log(tmp_path, path=tmp_path / "log.png")  # the run folder works too
    ax_l, ax_v = fig.axes[:2]
    assert [ln.get_label() for ln in ax_l.lines] == ["total", "coarse", "fine"]
    np.testing.assert_allclose(ax_l.lines[0].get_xdata(), [1, 5, 10])
    np.testing.assert_allclose(ax_l.lines[1].get_ydata(), [7, 3, -2])
    assert [ln.get_label() for ln in ax_v.lines] == ["mma@1", "mma@3", "mma@5"]
    np.testing.assert_allclose(ax_v.lines[2].get_ydata(), [20.0, 64.3])
    lo, hi = ax_v.get_ylim()  # the percent values are inside the axis, not off the chart
    assert lo <= 0.0 and hi >= 100.0 and ax_v.get_ylabel() == "validation (%)"
    assert "3 pairs" in ax_v.get_title() and ax_l.get_xlabel() == "optimiser step"
    _assert_png(tmp_path / "log.png")
    with pytest.raises(InputError, match="not found"):
        viz.plot_training_log(tmp_path / "nope.jsonl")
    with pytest.raises(ValueError, match="no 'train'"):
        viz.plot_training_log([{"event": "export"}])
