"""The verdict through coregister() and the CLI on small synthetic pairs with a known truth: do no
harm on aligned input, a real shift corrected, cloud parallax removed by a QA mask, duplicates,
--force / --strict, per-GCP sigma in the exports, the verdict in --json and the human summary."""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import rasterio
from _trust_data import texture_image, write_array

from ufm_coreg.api import coregister
from ufm_coreg.errors import CoregistrationError, RefusedError

FAST = dict(matcher="classical")


def _rough(size, seed, sigma=1.5):
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), sigma)


@pytest.fixture(scope="module")
def aligned_pair(tmp_path_factory):
    """The same texture twice with independent noise: nothing to correct."""
    d = tmp_path_factory.mktemp("aligned")
    ref = write_array(d / "ref.tif", texture_image(256, seed=4, noise=0.004))
    mov = texture_image(256, seed=4, noise=0.004)
    mov = np.clip(mov.astype(np.int32) + np.random.default_rng(9).integers(-40, 40, mov.shape), 0, 65535)
    return write_array(d / "mov.tif", mov.astype("uint16")), ref


def test_do_no_harm_on_aligned_input(aligned_pair, tmp_path):
    mov, ref = aligned_pair
    res = coregister(mov, ref, output=tmp_path / "out.tif", **FAST)
    v = res.report["verdict"]
    assert res.status == "aligned" and v["already_aligned"] and v["applied"] == "identity"
    assert v["reason_codes"][0]["code"] == "already_aligned"
    assert res.applied_transform.kind == "shift" and np.all(res.applied_transform.shift == 0)
    assert np.hypot(*res.transform(np.array([[128.0, 128.0]]))[0] - 128.0) < 0.1  # the fit itself is ~0
    assert res.report["solution"]["transform"] == {"kind": "shift", "shift": [0.0, 0.0]} or \
        res.report["solution"]["transform"]["shift"] == [0.0, 0.0]
    with rasterio.open(tmp_path / "out.tif") as o, rasterio.open(mov) as m:
        assert np.array_equal(o.read(1), m.read(1))  # the input, resampled with the identity
    assert sorted(os.listdir(tmp_path)) == ["out.gcps.gpkg", "out.points", "out.report.json", "out.tif"]  # no tile map


def test_a_real_shift_is_corrected_and_sigma_is_exported(aligned_pair, tmp_path):
    _, ref = aligned_pair
    mov = write_array(tmp_path / "mov.tif", texture_image(256, seed=4, shift=(2.4, -1.3), noise=0.004))
    res = coregister(mov, ref, output=tmp_path / "out.tif", gcp_csv=str(tmp_path / "g.csv"), transform="shift", **FAST)
    v = res.verdict
    assert res.status == "aligned" and not v["already_aligned"] and v["applied"] == "fitted", v
    np.testing.assert_allclose(res.transform.shift, [2.4, -1.3], atol=0.1)
    assert res.applied_transform is res.transform
    ev = v["evidence"]
    assert ev["significance"]["p_value"] < 1e-6 and ev["cross_validation"]["rmse_px"] < 0.2
    assert ev["similarity"]["gain"] > 0 and ev["coverage"]["hull_fraction"] > 0.4
    with open(tmp_path / "g.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(res.gcps) and {"sigma_px", "weight", "sigma2", "confidence"} <= set(rows[0])
    s = np.array([float(r["sigma_px"]) for r in rows])
    assert np.all(s > 0) and np.median(s) < 0.2
    summary = res.summary()
    assert summary["status"] == "aligned" and summary["verdict"]["status"] == "aligned"


def test_cloud_parallax_is_removed_by_the_qa_mask(tmp_path):
    """Ground aligned; a 'cloud' field over the upper 40 % whose texture is displaced by (2, 1) px
    in the moving image (parallax). Unmasked, the fit is pulled towards the clouds (the second-motion
    check excludes part of the cloud GCPs) and no significant correction remains; with the QA band
    (pre-collection BQA values: clear 20480, cloud 53248) the ground says: already aligned."""
    size = 384
    ground = texture_image(size, seed=6, noise=0.003).astype(np.float32)
    cloud_ref = _rough(size + 8, 3)
    cloud_ref = 30000 + 6000 * cloud_ref / cloud_ref.std()
    top = slice(0, int(0.4 * size))
    ref = ground.copy()
    ref[top] = cloud_ref[4:4 + size, 4:4 + size][top]
    mov = ground.copy()
    mov[top] = cloud_ref[3:3 + size, 2:2 + size][top]  # content displaced by (+2, +1) px
    r = write_array(tmp_path / "ref.tif", ref.astype("uint16"))
    m = write_array(tmp_path / "mov.tif", mov.astype("uint16"))
    qa = np.full((size, size), 20480, np.uint16)
    qa[top] = 53248
    q = write_array(tmp_path / "x_BQA.tif", qa)
    free = coregister(m, r, transform="shift", cloud_screen="none", **FAST)  # no mask at all
    masked = coregister(m, r, transform="shift", moving_qa=q, reference_qa=q, **FAST)
    # the second-motion check finds the cloud GCPs moving against the ground and excludes part of them
    # (its smooth ground field absorbs part of the step, so the fit stays pulled towards the clouds),
    # and what remains is not a significant correction: the output is left as it is
    assert np.hypot(*free.transform.shift) > 0.3
    motion = [st for st in free.report["gcps"]["stages"] if st["name"] == "second motion"]
    assert motion and motion[0]["n_excluded"] > 0.2 * motion[0]["n_in"], free.report["gcps"]["stages"]
    assert free.verdict["applied"] == "identity"
    assert np.hypot(*masked.transform.shift) < 0.05 and masked.verdict["already_aligned"]
    assert masked.gcps.ref_xy[:, 1].min() > 0.4 * size  # no GCP under the cloud mask
    mrep = masked.report["masks"]
    assert mrep["moving"]["masked_fraction"] == pytest.approx(0.4 + 2 / size, abs=0.01)
    names = [s["name"] for s in masked.report["gcps"]["stages"]]
    assert names[0] == "masks" and "de-duplication" in names


def test_duplicates_from_overlapping_tiles_are_merged(aligned_pair):
    mov, ref = aligned_pair
    res = coregister(mov, ref, tile_size=128, tile_overlap=96, thin_cell_px=0, **FAST)
    dedup = [s for s in res.report["gcps"]["stages"] if s["name"] == "de-duplication"][0]
    assert dedup["n_in"] > dedup["n_out"] > 0
    ind = res.report["verdict"]["evidence"]["gcps"]["n_independent"]
    assert ind == len(res.gcps) <= dedup["n_out"]
    d = np.sqrt(((res.gcps.ref_xy[:, None] - res.gcps.ref_xy[None]) ** 2).sum(-1))
    assert (d + np.eye(len(d)) * 99).min() > 1.0  # no two kept GCPs within 1 px


def test_force_strict_and_the_cli(aligned_pair, tmp_path):
    from click.testing import CliRunner

    from ufm_coreg.cli.main import cli

    mov, ref = aligned_pair
    run = CliRunner().invoke
    # the verdict in --json and in the human summary
    r = run(cli, [mov, ref, "-o", str(tmp_path / "a.tif"), "--matcher", "classical", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["status"] == "aligned" and s["verdict"]["already_aligned"] and s["verdict"]["applied"] == "identity"
    r = run(cli, [mov, ref, "-o", str(tmp_path / "b.tif"), "--matcher", "classical"])
    assert r.exit_code == 0 and r.stdout.startswith("aligned:") and "already aligned" in r.stdout
    # a mask leaves a 128² corner: 9 GCPs spanning 6 % of the overlap -> warnings
    keep = np.zeros((256, 256), np.uint8)
    keep[:128, :128] = 1
    mask = write_array(tmp_path / "keep.tif", keep)
    base = [mov, ref, "--matcher", "classical", "--moving-mask", mask, "--transform", "shift", "--json"]
    r = run(cli, base + ["-o", str(tmp_path / "c.tif")])
    assert r.exit_code == 0 and json.loads(r.stdout)["verdict"]["status"] == "aligned-with-warnings", r.output
    # --strict: warnings refuse, exit 1, nothing written
    r = run(cli, base + ["-o", str(tmp_path / "d.tif"), "--strict"])
    assert r.exit_code == 1 and not (tmp_path / "d.tif").exists()
    s = json.loads(r.stdout)
    assert s["verdict"]["status"] == "refused" and s["verdict"]["reason_codes"][0]["code"] == "warnings_not_accepted"
    # --force: written anyway, the exit code and the summary still say refused
    r = run(cli, base + ["-o", str(tmp_path / "e.tif"), "--strict", "--force"])
    assert r.exit_code == 1 and (tmp_path / "e.tif").exists()
    s = json.loads(r.stdout)
    assert s["status"] == "refused" and s["verdict"]["evidence"]["forced"] and s["output"] == str(tmp_path / "e.tif")
    assert s["verdict"]["warning_codes"][-1] == {"code": "forced"}
    r = run(cli, base[:-1] + ["-o", str(tmp_path / "f.tif"), "--strict", "--force"])
    assert r.exit_code == 1 and r.stdout.startswith("refused (forced):")
    # the API: RefusedError carries the result
    with pytest.raises(RefusedError) as info:
        coregister(mov, ref, output=tmp_path / "g.tif", min_quality="aligned", moving_mask=mask, transform="shift",
                   **FAST)
    assert info.value.result.status == "refused" and not (tmp_path / "g.tif").exists()
    assert info.value.result.report["verdict"]["reason_codes"][0]["code"] == "warnings_not_accepted"
    # noise against an image is refused before any fit: there is nothing to force
    noise = write_array(tmp_path / "noise.tif", np.random.default_rng(3).uniform(0, 9, (256, 256)).astype("float32"))
    with pytest.raises(CoregistrationError) as info:
        coregister(noise, ref, output=tmp_path / "h.tif", force=True, **FAST)
    assert info.value.result.status == "refused" and not (tmp_path / "h.tif").exists()
    assert info.value.result.transform is None and not info.value.result.report["forced"]


def test_cli_mask_options_reach_the_report(tmp_path):
    from click.testing import CliRunner

    from ufm_coreg.cli.main import cli

    ref = texture_image(256, seed=8, noise=0.003)
    r = write_array(tmp_path / "ref.tif", ref)
    m = write_array(tmp_path / "mov.tif", texture_image(256, seed=8, shift=(1.5, 0.5), noise=0.003))
    qa = np.full((256, 256), 20480, np.uint16)
    qa[:64] = 53248  # cloud
    qa[64:80] = 28672  # cirrus: not in --qa-classes below
    q = write_array(tmp_path / "scene_BQA.tif", qa)
    rep = tmp_path / "run.report.json"
    res = CliRunner().invoke(cli, [m, r, "-o", str(tmp_path / "o.tif"), "--matcher", "classical", "--moving-qa", q,
                                   "--reference-qa", q, "--qa-classes", "cloud", "--cloud-screen", "--report", str(rep),
                                   "--tile-map", str(tmp_path / "tiles.geojson"), "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(rep.read_text())
    srcs = report["masks"]["moving"]["sources"]
    assert [s["kind"] for s in srcs] == ["QA band", "cloud screen"] and srcs[0]["classes"] == ["fill", "cloud"]
    assert report["config"]["masks"]["cloud_screen"] == "both" and report["config"]["masks"]["qa_classes"] == ["cloud"]
    gcps = report["gcps"]
    assert gcps["stages"][0]["name"] == "masks"
    assert report["verdict"]["applied"] == "fitted"
    assert (tmp_path / "tiles.geojson").exists() and report["outputs"]["tile_map"] == str(tmp_path / "tiles.geojson")
