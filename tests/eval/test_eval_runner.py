"""Runner selftests (truth in -> AUC 100, 20 px off -> AUC@10 0), rotation search, outputs and the CLI."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from ufm_coreg.geo.homography import apply_homography
from ufm_coreg.eval.pairs import EvalPair, translation, warp_with_homography
from ufm_coreg.eval.report import markdown_table, write_results
from ufm_coreg.eval.runner import evaluate, match_pair, rotate_image
from ufm_coreg.matching.base import MatchResult


def texture(h, w, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 3)
    return img + 0.5 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 10) * 4


class Oracle:
    """Returns a grid of exact matches from the pair's ground truth, optionally moved by ``offset``."""

    def __init__(self, name, H_of, offset=(0.0, 0.0)):
        self.name, self.H_of, self.offset = name, H_of, np.asarray(offset, float)

    def match(self, image0, image1, modalities=("optical", "optical"), mask0=None, mask1=None):
        H = self.H_of(image0)
        ys, xs = np.mgrid[8:image0.shape[0] - 8:16, 8:image0.shape[1] - 8:16]
        k0 = np.c_[xs.ravel(), ys.ravel()].astype(float)
        return MatchResult(k0, apply_homography(H, k0) + self.offset, np.ones(len(k0)))

    def match_batch(self, pairs, modalities=("optical", "optical"), masks=None):
        return [self.match(a, b) for a, b in pairs]


class PhaseShift:
    """A shift-only matcher (global phase correlation): blind to rotations, so it needs the search."""

    name = "phase"

    def match(self, image0, image1, modalities=("optical", "optical"), mask0=None, mask1=None):
        import cv2

        if image0.shape != image1.shape:
            return MatchResult.empty()
        (dx, dy), resp = cv2.phaseCorrelate(image0.astype(np.float32), image1.astype(np.float32))
        ys, xs = np.mgrid[16:image0.shape[0] - 16:24, 16:image0.shape[1] - 16:24]
        k0 = np.c_[xs.ravel(), ys.ravel()].astype(float)
        return MatchResult(k0, k0 + [dx, dy], np.full(len(k0), min(max(resp, 0.0), 1.0)))

    def match_batch(self, pairs, modalities=("optical", "optical"), masks=None):
        return [self.match(a, b) for a, b in pairs]


def make_pairs(n=4):
    pairs, table = [], {}
    for i in range(n):
        img0 = texture(96, 128, seed=i)
        H = translation(3.0 + i, -2.0) @ np.array([[1.01, -0.02, 0], [0.02, 1.01, 0], [0, 0, 1]])
        img1, v1 = warp_with_homography(img0, np.linalg.inv(H), img0.shape)
        table[id(img0)] = H
        pairs.append(EvalPair("synthetic", "cat-a" if i < 2 else "cat-b", str(i), img0, img1, H,
                              ("optical", "optical"), None, v1))
    return pairs, (lambda image0: table[id(image0)])


def test_truth_gives_auc_100_and_20px_gives_0():
    pairs, H_of = make_pairs()
    res = evaluate({"truth": Oracle("truth", H_of), "off20": Oracle("off20", H_of, (20.0, 0.0))}, pairs)
    t = res["summary"]["truth"]["synthetic"]
    assert t["overall"]["n_pairs"] == 4 and t["cat-a"]["n_pairs"] == 2 and t["cat-b"]["n_pairs"] == 2
    assert [t["overall"][k] for k in ("auc@3", "auc@5", "auc@10")] == pytest.approx([100, 100, 100], abs=1e-3)
    assert t["overall"]["mma@1"] == 1.0 and t["overall"]["success_rate"] == 1.0
    assert t["overall"]["HV_rmse"] == pytest.approx(0.0, abs=1e-6)
    o = res["summary"]["off20"]["synthetic"]["overall"]
    assert o["auc@10"] == 0.0 and o["success_rate"] == 0.0 and o["mma"][-1] == 0.0
    assert o["median_corner_error"] == pytest.approx(20.0, abs=1e-3)
    assert math.isnan(o["HV_rmse"])
    rows = [r for r in res["pairs"] if r["matcher"] == "truth"]
    assert len(rows) == 4 and all(r["n_inliers"] == r["n_matches"] > 0 for r in rows)
    assert o["fps"] > 0 and o["weights_mb"] is None


@pytest.mark.parametrize("fit", ["similarity", "affine"])
def test_the_fitted_model_can_be_the_truths_own(fit):
    """``fit_model`` similarity/affine (the SRIF truth's own models): exact matches of a similarity
    still give AUC 100, a match set 20 px off still 0; the config and the table say which model."""
    pairs, H_of = make_pairs()
    res = evaluate({"truth": Oracle("truth", H_of), "off20": Oracle("off20", H_of, (20.0, 0.0))}, pairs, fit_model=fit)
    assert res["summary"]["truth"]["synthetic"]["overall"]["auc@3"] == pytest.approx(100, abs=1e-3)
    assert res["summary"]["off20"]["synthetic"]["overall"]["auc@10"] == 0.0
    assert res["config"]["fit_model"] == fit and res["config"]["ransac"] == f"MAGSAC {fit}"
    assert f"Corner error of the MAGSAC {fit}" in markdown_table(res)


def test_a_crashing_matcher_is_a_failed_pair():
    pairs, _ = make_pairs(2)

    class Broken:
        name = "broken"

        def match(self, *a, **k):
            raise RuntimeError("boom")

    res = evaluate({"broken": Broken()}, pairs, warmup=True)
    assert all("boom" in r["error"] for r in res["pairs"])
    assert res["summary"]["broken"]["synthetic"]["overall"]["success_rate"] == 0.0


@pytest.mark.parametrize("angle", [90, 180, 270, 30])
def test_rotate_image_maps_coordinates(angle):
    h, w = 40, 60
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.dstack([x, y])
    rot, valid, R = rotate_image(img, angle)
    q = np.argwhere(valid)[::7][:, ::-1].astype(float)
    p = apply_homography(np.linalg.inv(R), q)
    tol = 1e-6 if angle % 90 == 0 else 0.1
    np.testing.assert_allclose(rot[valid][::7], p, atol=tol)
    if angle == 90:
        assert rot.shape[:2] == (w, h)
        # counter-clockwise as displayed: the top-right pixel goes to the top-left
        np.testing.assert_array_equal(rot[0, 0], [w - 1, 0])


def test_rotation_search_finds_the_quarter_turn():
    img0 = texture(128, 128, seed=5)
    rot, _, R = rotate_image(img0, 90)
    img1 = np.roll(rot, (3, -5), axis=(0, 1))  # then shifted by (-5, +3)
    H_gt = translation(-5.0, 3.0) @ R
    pair = EvalPair("synthetic", "rot", "0", img0, img1, H_gt, ("optical", "optical"))
    res0, _, info0 = match_pair(PhaseShift(), pair, rotation_search=False)
    res, secs, info = match_pair(PhaseShift(), pair, rotation_search=True)
    assert info0["rotation"] == 0.0 and info["rotation"] == 270.0  # undoing a 90° turn
    err = np.linalg.norm(apply_homography(H_gt, res.keypoints0) - res.keypoints1, axis=1)
    inner = (res.keypoints0 > 24).all(1) & (res.keypoints0 < 104).all(1)  # away from the roll seam
    assert np.median(err[inner]) < 0.5
    err0 = np.linalg.norm(apply_homography(H_gt, res0.keypoints0) - res0.keypoints1, axis=1)
    assert np.median(err0) > 20
    out = evaluate({"phase": PhaseShift()}, [pair], rotation_search=True)
    assert out["pairs"][0]["rotation"] == 270.0 and out["config"]["rotation_search"] is True


def test_rotation_search_ranks_by_a_matchers_own_support():
    """A matcher that reports extras["support"] (UFM: its evidence before the fine pass) is ranked by
    it, not by the size of the set it returns: a big set with little support loses."""
    img0 = texture(96, 96, seed=6)
    pair = EvalPair("synthetic", "rot", "0", img0, img0.copy(), np.eye(3), ("optical", "optical"))

    class Padded:
        """At 0°: 40 exact matches with support 40. At other angles: 200 matches on one wrong shift
        (all inliers of their own fit) that report support 10, or none."""

        name = "padded"

        def __init__(self, report):
            self.report = report

        def match(self, i0, i1, mods, m0=None, m1=None):
            rng = np.random.default_rng(i1.shape[0] * 7 + int(i1[5, 7] * 1000))
            same = i1.shape == img0.shape and np.array_equal(i1, img0)
            n = 40 if same else 200
            k0 = rng.uniform(10, 80, (n, 2))
            k1 = k0 if same else k0 + 3.0
            extras = {"support": n if same else 10} if self.report else {}
            return MatchResult(k0, k1, np.ones(n), None, extras)

    _, _, info = match_pair(Padded(report=True), pair, rotation_search=True)
    assert info["rotation"] == 0.0
    _, _, info = match_pair(Padded(report=False), pair, rotation_search=True)
    assert info["rotation"] != 0.0  # without it the biggest consistent set wins


def test_outputs_markdown_json_png(tmp_path):
    pairs, H_of = make_pairs()
    res = evaluate({"truth": Oracle("truth", H_of), "off20": Oracle("off20", H_of, (20.0, 0.0))}, pairs)
    md = markdown_table(res)
    assert "### synthetic" in md and "| **overall** | truth | 4 | 100.0 | 100.0 | 100.0 |" in md
    assert "| cat-b | off20 | 2 | 0.0 | 0.0 | 0.0 |" in md
    written = write_results(res, tmp_path)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["summary"]["truth"]["synthetic"]["overall"]["auc@10"] == pytest.approx(100.0)
    assert data["summary"]["off20"]["synthetic"]["overall"]["HV_rmse"] is None  # NaN -> null
    png = tmp_path / "mma_synthetic.png"
    assert written["mma:synthetic"] == png and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


def test_cli_evaluate_same_grid(shared_data, tmp_path):
    from ufm_coreg.cli.main import cli

    out = tmp_path / "ev"
    r = CliRunner().invoke(cli, ["evaluate", "--set", "same-grid", "--matchers", "sift", "--limit", "1",
                                 "--data", str(shared_data), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "### same-grid" in r.output and "| **overall** | sift | 5 |" in r.output
    data = json.loads((out / "results.json").read_text())
    assert data["config"]["set"] == "same-grid" and data["config"]["limit"] == 1
    assert data["config"]["matcher_settings"]["sift"].startswith("SiftMatcher(max_keypoints=")
    assert len(data["pairs"]) == 5 and {p["matcher"] for p in data["pairs"]} == {"sift"}
    assert (out / "results.md").exists() and (out / "mma_same-grid.png").exists()
    # L8 red/SWIR2 is an easy pair for SIFT
    row = next(p for p in data["pairs"] if p["category"] == "Red-SWIR (L8 B4/B7)")
    assert row["corner_error"] < 5


def test_cli_evaluate_errors(tmp_path, shared_data):
    from ufm_coreg.cli.main import cli

    r = CliRunner().invoke(cli, ["evaluate", "--matchers", "surf", "--data", str(shared_data),
                                 "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "unknown matcher 'surf'" in r.output
    r = CliRunner().invoke(cli, ["evaluate", "--set", "hpatches", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2


def test_build_matcher_passes_ufm_options():
    import dataclasses

    from ufm_coreg.eval.matchers import build_matcher
    from ufm_coreg.eval.runner import describe_matcher
    from ufm_coreg.matching.ufm import PRESETS

    preset = dataclasses.replace(PRESETS["pair"], guided_step=16, guided_template=48)
    m = build_matcher("ufm", ufm_max_side=0, ufm_options={"preset": preset, "max_matches": 500})
    assert (m.preset, m.max_side, m.max_matches) == (preset, None, 500)
    # the effective settings, defaults included, are what a result records
    text = describe_matcher(m)
    for part in ("max_side=None", "max_matches=500", "guided_template=48", "guided_step=16", "verify_px=2.0",
                 "structural_hypothesis='sar'"):
        assert part in text, text
    assert describe_matcher(Oracle("truth", None)) == "Oracle"
    net = build_matcher("ufm-net", ufm_options={"preset": preset})
    assert net.preset == dataclasses.replace(preset, guided=False)
    assert build_matcher("ufm-net").preset == dataclasses.replace(PRESETS["pair"], guided=False)
    assert build_matcher("ufm", ufm_options={"preset": "scene"}).preset is PRESETS["scene"]


def test_cli_evaluate_refuses_an_unknown_ufm_option(tmp_path, shared_data):
    from ufm_coreg.cli.main import cli

    out = tmp_path / "x"
    r = CliRunner().invoke(cli, ["evaluate", "--set", "same-grid", "--matchers", "ufm", "--ufm-option", "stepp=16",
                                 "--data", str(shared_data), "--out", str(out)])
    assert r.exit_code == 2 and "matcher ufm has no option 'stepp'" in r.output and "max_matches" in r.output
    assert not out.exists()
    # a field of the preset is named as such, with how to set it from Python
    r = CliRunner().invoke(cli, ["evaluate", "--set", "same-grid", "--matchers", "ufm", "--ufm-option",
                                 "guided_step=16", "--data", str(shared_data), "--out", str(out)])
    assert r.exit_code == 2 and "'guided_step' is a field of the UFM matcher's preset" in r.output, r.output
    assert "dataclasses.replace(PRESETS" in r.output and not out.exists()
    r = CliRunner().invoke(cli, ["evaluate", "--matchers", "ufm", "--ufm-option", "guided_step",
                                 "--data", str(shared_data), "--out", str(out)])
    assert r.exit_code == 2 and "--ufm-option: 'guided_step' is not KEY=VAL" in r.output and not out.exists()


def test_cli_evaluate_fit_auto_records_the_chosen_model(shared_data, tmp_path):
    from ufm_coreg.cli.main import cli

    out = tmp_path / "ev"
    r = CliRunner().invoke(cli, ["evaluate", "--set", "same-grid", "--matchers", "sift", "--limit", "1",
                                 "--fit", "auto", "--no-plots", "--data", str(shared_data), "--out", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads((out / "results.json").read_text())
    assert data["config"]["fit_model"] == "auto" and "GRIC" in data["config"]["ransac"]
    assert "--fit auto" in data["config"]["command"]
    fits = {p["category"]: p["fit"] for p in data["pairs"]}
    assert set(fits.values()) <= {"similarity", "affine", "homography", None}
    # an easy pair for SIFT: some model is chosen and it is right
    assert fits["Red-SWIR (L8 B4/B7)"] is not None
    row = next(p for p in data["pairs"] if p["category"] == "Red-SWIR (L8 B4/B7)")
    assert row["corner_error"] < 5


def test_the_report_notes_what_is_known_of_a_scored_categorys_truth():
    """A category whose truth an audit found off gets its note, in results and in the markdown;
    other sets and categories get none."""
    pairs, H_of = make_pairs()
    assert evaluate({"truth": Oracle("truth", H_of)}, pairs)["notes"] == []
    renamed = [EvalPair("srif-published", "Optical-Optical", p.id, p.image0, p.image1, p.H_gt, p.modalities,
                        p.mask0, p.mask1) for p in pairs[:2]]
    renamed += [EvalPair("srif-product", "Optical-SAR", p.id, p.image0, p.image1, p.H_gt, p.modalities,
                         p.mask0, p.mask1) for p in pairs[2:]]
    res = evaluate({"truth": Oracle("truth", H_of)}, renamed)
    assert len(res["notes"]) == 2
    assert res["notes"][0].startswith("SRIF's Optical-Optical truth leaves")
    assert "audit_srif_residual.py" in res["notes"][0]
    assert res["notes"][1].startswith("SRIF's Optical-SAR truth does not describe its images")
    assert "audit_srif_residual.py" in markdown_table(res)
    # Optical-Map's note is for the product regime only
    maps = [EvalPair("srif-published", "Optical-Map", p.id, p.image0, p.image1, p.H_gt, p.modalities, p.mask0,
                     p.mask1) for p in pairs[:1]]
    assert evaluate({"truth": Oracle("truth", H_of)}, maps)["notes"] == []


def test_scene_disjoint_notes_weights_not_trained_with_the_split():
    """Scoring the scene-disjoint set with weights whose training config did not hold its scenes out
    adds a note naming the matcher and the weights' sources; weights trained with the split, other
    sets and matchers without weights add none."""
    from types import SimpleNamespace

    from ufm_coreg.eval.runner import _holdout_notes

    def matcher(holdout):
        meta = {"config": {"data": {"holdout": holdout}}, "sources": ["floods-red-vv", "srif-optical-optical"]}
        return SimpleNamespace(model=SimpleNamespace(weights_meta=meta))

    rows = [{"set": "scene-disjoint", "category": "S1-S2 (Volkov Texas)"}]
    notes = _holdout_notes({"ufm": matcher("none"), "sift": object()}, rows)
    assert len(notes) == 1 and "'ufm'" in notes[0] and "floods-red-vv, srif-optical-optical" in notes[0]
    assert _holdout_notes({"ufm": matcher("scene-disjoint")}, rows) == []
    assert _holdout_notes({"ufm": matcher("none")}, [{"set": "same-grid", "category": "x"}]) == []
