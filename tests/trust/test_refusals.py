"""Pairs that cannot be matched are refused, with a reason, and nothing is written: 24 constructed
cases (tests/trust/_unmatchable.py: unrelated places and sensors, noise, featureless and cloud-covered
images, rotated and mirrored copies), each with UFM and the shipped default weights (what ``auto``
uses for every cross-modal pair, guided re-matching included), the classical matcher, the structural
matcher (``auto`` without weights) and SIFT, whose many spurious matches exercise the verdict rather than the matcher."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from _trust_data import write_array
from _unmatchable import CASES

from ufm_coreg.api import coregister
from ufm_coreg.errors import CoregistrationError
from ufm_coreg.geo.reasons import CODES, data_fields

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def pairs(shared_data, tmp_path_factory):
    d = tmp_path_factory.mktemp("unmatchable")
    out = {}
    for i, (name, build) in enumerate(CASES.items()):
        mov, ref, mods = build(shared_data, np.random.default_rng(i))
        out[name] = (write_array(d / f"m{i}.tif", mov.astype("float32")),
                     write_array(d / f"r{i}.tif", ref.astype("float32")), mods)
    return out


def test_there_are_at_least_twenty_cases():
    assert len(CASES) >= 20


@pytest.mark.parametrize("matcher", ["ufm", "classical", "structural", "sift"])
@pytest.mark.parametrize("name", list(CASES))
def test_unmatchable_pair_is_refused_and_nothing_is_written(pairs, tmp_path, name, matcher):
    mov, ref, mods = pairs[name]
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(CoregistrationError) as info:
        coregister(mov, ref, output=out / "aligned.tif", matcher=matcher, moving_modality=mods[0],
                   reference_modality=mods[1], gcps=str(out / "gcps.gpkg"))
    assert os.listdir(out) == []
    result = getattr(info.value, "result", None)
    assert result is not None and result.status == "refused"
    verdict = result.report["verdict"]
    assert verdict["status"] == "refused" and verdict["reasons"] and verdict["applied"] == "none"
    assert result.report["solution"] is None and verdict["suggestions"]
    assert_coded(verdict)


def assert_coded(verdict):
    """Every reason, warning and suggestion of the verdict carries a code of its own from CODES with
    the data fields its entry lists, one code per message, in the messages' order."""
    for key in ("reason", "warning", "suggestion"):
        messages, coded = verdict[key + "s"], verdict[key + "_codes"]
        assert len(coded) == len(messages), (key, messages, coded)
        for message, c in zip(messages, coded):
            assert c["code"] in CODES and c["code"] != "other", (key, message, c)
            assert set(c) - {"code"} == set(data_fields(c["code"])), (key, message, c)


def test_a_refused_run_keeps_an_explicit_report_and_its_tile_map(pairs, tmp_path):
    from click.testing import CliRunner

    from ufm_coreg.cli.main import cli

    mov, ref, mods = pairs["S1 VV vs the L8 cumulus field"]
    rep = tmp_path / "evidence.report.json"
    r = CliRunner().invoke(cli, [mov, ref, "-o", str(tmp_path / "a.tif"), "--matcher", "sift", "--moving-modality",
                                 "sar", "--report", str(rep), "--json"])
    assert r.exit_code == 1, r.output
    summary = json.loads(r.stdout)
    assert summary["status"] == "failed" and summary["verdict"]["status"] == "refused"
    assert_coded(summary["verdict"])
    assert summary["error"].startswith("refused:") and summary["output"] is None
    assert sorted(os.listdir(tmp_path)) == ["evidence.report.json", "evidence.tiles.geojson"]
    report = json.loads(rep.read_text())
    assert report["status"] == "refused" and report["solution"] is None
    tiles = json.loads((tmp_path / "evidence.tiles.geojson").read_text())
    assert len(tiles["features"]) == report["tiles"]["n_total"]
    assert report["outputs"]["tile_map"] == str(tmp_path / "evidence.tiles.geojson")


def test_the_coarse_search_trusts_no_displacement_between_unmatchable_images(pairs):
    """ufm_coreg.coarse: on none of the 24 pairs do enough templates agree on one displacement for it
    to move the tiles (measured: of the pairs with at least 8 matched templates, at most 57 % agree;
    the threshold is 75 %)."""
    from ufm_coreg.coarse import MIN_AGREEING, MIN_AGREEMENT, coarse_offset
    from ufm_coreg.geo.grid import GridSpec
    from ufm_coreg.geo.raster import open_raster, select_bands

    shares = {}
    for name, (mov, ref, mods) in pairs.items():
        m, r = open_raster(mov, "moving"), open_raster(ref, "reference")
        out = coarse_offset((m.path, select_bands(m, 1, False, "")), (r.path, select_bands(r, 1, False, "")),
                            GridSpec.of_raster(r), mods)
        assert not out["confident"] and not out["applied"] and out["offset"] == [0, 0], (name, out)
        if out["n_matches"] >= MIN_AGREEING:  # fewer fail the count before the share counts
            shares[name] = out["n_agreeing"] / out["n_matches"]
    assert len(shares) >= 15 and max(shares.values()) < MIN_AGREEMENT
