"""The QGIS plugin's side of the engine contract, checked against the engine itself from the venv.

The plugin's bridge (``qgis_plugin/ufm_coreg_qgis/engine.py``) and its words (``texts.py``) import
nothing from QGIS, so they load here next to the engine: the summary protocol the plugin reads is
the one the engine prints, every verdict code the plugin words is one the engine has, and each
wording uses only data that code carries (its catalogue entry in ``ufm_coreg.geo.reasons.CODES``
lists them in parentheses). The real engine's ``--json`` summary, success and refusal, passes the
plugin's protocol check and lists the files the run wrote.
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PLUGIN = REPO / "qgis_plugin" / "ufm_coreg_qgis"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_ufm_qgis_{name}", PLUGIN / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bridge():
    return _load("engine")


@pytest.fixture(scope="module")
def texts():
    return _load("texts")


def test_the_plugin_reads_the_protocol_the_engine_prints(bridge):
    from ufm_coreg.api import SUMMARY_PROTOCOL

    assert bridge.SUMMARY_PROTOCOL == SUMMARY_PROTOCOL


def test_every_worded_code_is_an_engine_code_with_that_data(texts):
    from ufm_coreg.geo.reasons import CODES

    for code, templates in texts.VERDICT_TEXTS.items():
        assert code in CODES and code != "other", code
        listed = re.search(r"\(([^()]*)\)\s*$", CODES[code])
        data = {n.strip() for n in listed.group(1).split(",")} if listed else set()
        for template in templates:
            fields = texts._field_names(template)
            assert fields <= data, (code, fields - data, CODES[code])


def _engine():
    return Path(sys.executable).with_name("ufm-coreg")


def _raster(path, array):
    import rasterio
    from rasterio.transform import Affine

    with rasterio.open(path, "w", driver="GTiff", width=array.shape[1], height=array.shape[0], count=1,
                       dtype="float32", crs="EPSG:32633", transform=Affine(10, 0, 500000, 0, -10, 4000000)) as d:
        d.write(array.astype(np.float32), 1)
    return str(path)


@pytest.fixture(scope="module")
def rasters(tmp_path_factory):
    from scipy.ndimage import gaussian_filter

    folder = tmp_path_factory.mktemp("contract")
    ref = gaussian_filter(np.random.default_rng(1).normal(size=(256, 256)), 4) * 1000 + 500
    noise = np.random.default_rng(2).uniform(100, 1100, ref.shape)
    return {"reference": _raster(folder / "ref.tif", ref), "noise": _raster(folder / "noise.tif", noise)}


def _run(args):
    engine = _engine()
    if not engine.exists():
        pytest.skip(f"the venv's engine {engine} is missing: pip install -e . in the venv")
    proc = subprocess.run([str(engine), "coregister", *args, "--matcher", "classical", "--transform", "shift",
                           "--tile-size", "128", "--max-tiles", "16", "--device", "cpu", "--json"],
                          capture_output=True, text=True, timeout=300)
    return proc.returncode, json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_successful_summary_passes_the_plugins_check(bridge, rasters, tmp_path):
    out, report = tmp_path / "same.tif", tmp_path / "same.report.json"
    code, summary = _run([rasters["reference"], rasters["reference"], "-o", str(out), "--report", str(report)])
    assert code == 0, summary
    assert bridge.protocol_problem(summary) is None
    written = bridge.declared_outputs(summary)
    assert bridge.same_file(written["raster"], str(out)) and bridge.same_file(written["report"], str(report))
    assert all(os.path.isfile(p) for p in written.values()), written


@pytest.mark.slow
def test_a_refused_summary_lists_its_evidence(bridge, rasters, tmp_path):
    """Refused with a report asked for: the plugin keeps what this lists (from the summary, or from the
    report it names when the summary carries no outputs) and nothing else."""
    report = tmp_path / "r.report.json"
    code, summary = _run([rasters["noise"], rasters["reference"], "-o", str(tmp_path / "a.tif"),
                          "--report", str(report)])
    assert code == 1 and summary["verdict"]["status"] == "refused", summary
    if "protocol" in summary:
        assert bridge.protocol_problem(summary) is None
    written = bridge.declared_outputs(summary)
    assert sorted(written) == ["report", "tile_map"], written
    assert bridge.same_file(written["report"], str(report))
    assert bridge.same_file(written["tile_map"], str(tmp_path / "r.tiles.geojson"))
    assert sorted(os.listdir(tmp_path)) == ["r.report.json", "r.tiles.geojson"]
