"""The plugin registers the ``ufm`` provider and ``ufm:coregister`` with the expected parameters."""
from __future__ import annotations

import sys

import pytest

pytest.importorskip("qgis.core", reason="qgis is not importable; tests/qgis run under /usr/bin/python3")

from qgis.core import (  # noqa: E402
    QgsApplication,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterDefinition,
    QgsProcessingParameterEnum,
    QgsProcessingParameterFileDestination,
    QgsProcessingParameterRasterDestination,
    QgsProcessingParameterRasterLayer,
    QgsProcessingParameterVectorDestination,
)

pytestmark = pytest.mark.qgis


def test_classfactory_imports_nothing_heavy(qgis_session, tmp_path):
    # in a fresh QGIS process (this one has pytest's conftests loaded): load the plugin, create the
    # algorithm, and list the engine-side modules that got imported
    import subprocess

    from conftest import PLUGIN_ROOT

    script = tmp_path / "probe.py"
    script.write_text(
        "import sys\n"
        "from qgis.core import QgsApplication\n"
        "app = QgsApplication([], False); app.initQgis()\n"
        f"sys.path.insert(0, {str(PLUGIN_ROOT)!r})\n"
        "import ufm_coreg_qgis\n"
        "plugin = ufm_coreg_qgis.classFactory(None); plugin.initProcessing()\n"
        "alg = QgsApplication.processingRegistry().createAlgorithmById('ufm:coregister')\n"
        "assert alg is not None\n"
        "print('HEAVY', [m for m in ('torch', 'rasterio', 'ufm_coreg', 'scipy', 'cv2', 'numpy')"
        " if m in sys.modules])\n"
        "del alg; plugin.unload(); app.exitQgis()\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                          cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stdout, proc.stdout


def test_provider_and_algorithm_are_registered(plugin):
    registry = QgsApplication.processingRegistry()
    provider = registry.providerById("ufm")
    assert provider is not None, [p.id() for p in registry.providers()]
    assert provider.name() == "UFM co-registration"
    alg = registry.algorithmById("ufm:coregister")
    assert alg is not None
    assert alg.name() == "coregister"
    assert alg.displayName() == "Co-register with UFM"
    assert alg.group() == "Co-registration"
    assert alg.shortHelpString() and "Transform" in alg.shortHelpString()
    assert alg.helpUrl().startswith("file://") and alg.helpUrl().endswith("coregister.html")
    assert not alg.icon().isNull()


def test_unload_removes_provider_and_setting(qgis_session):
    from processing.core.ProcessingConfig import ProcessingConfig
    from ufm_coreg_qgis.settings import ENGINE_SETTING

    registry = QgsApplication.processingRegistry()
    plugin = qgis_session["plugin"]
    assert ENGINE_SETTING in ProcessingConfig.settings
    plugin.unload()
    try:
        assert registry.providerById("ufm") is None
        assert registry.algorithmById("ufm:coregister") is None
        assert ENGINE_SETTING not in ProcessingConfig.settings
    finally:
        plugin.initProcessing()
    assert registry.algorithmById("ufm:coregister") is not None
    assert ENGINE_SETTING in ProcessingConfig.settings


def test_parameters(plugin):
    alg = QgsApplication.processingRegistry().createAlgorithmById("ufm:coregister")
    params = {p.name(): p for p in alg.parameterDefinitions()}
    assert set(params) == {
        "MOVING", "MOVING_BAND", "MOVING_MODALITY", "REFERENCE", "REFERENCE_BAND",
        "REFERENCE_MODALITY", "TRANSFORM", "RESAMPLING", "MATCHER", "TILE_SIZE", "MAX_TILES",
        "DEVICE", "MOVING_QA", "MOVING_QA_TYPE", "REFERENCE_QA", "REFERENCE_QA_TYPE", "CLOUD_SCREEN",
        "STRICT", "OUTPUT", "GCPS", "POINTS", "REPORT"}
    quality = {"MOVING_QA", "MOVING_QA_TYPE", "REFERENCE_QA", "REFERENCE_QA_TYPE", "CLOUD_SCREEN", "STRICT"}
    advanced = {n for n, p in params.items() if p.flags() & QgsProcessingParameterDefinition.FlagAdvanced}
    assert advanced == {"MATCHER", "TILE_SIZE", "MAX_TILES", "DEVICE"} | quality
    optional = {n for n, p in params.items() if p.flags() & QgsProcessingParameterDefinition.FlagOptional}
    assert optional == {"GCPS", "POINTS", "REPORT", "MOVING_BAND", "REFERENCE_BAND", "MOVING_QA", "REFERENCE_QA"}
    for name in quality:  # each new option explains itself in the dialog
        assert len(params[name].help()) > 40, name
    assert isinstance(params["MOVING_QA"], QgsProcessingParameterRasterLayer)
    assert isinstance(params["STRICT"], QgsProcessingParameterBoolean) and params["STRICT"].defaultValue() is False
    assert params["CLOUD_SCREEN"].defaultValue() is False
    assert params["MOVING_QA_TYPE"].options()[params["MOVING_QA_TYPE"].defaultValue()].startswith("auto")
    assert isinstance(params["OUTPUT"], QgsProcessingParameterRasterDestination)
    assert isinstance(params["GCPS"], QgsProcessingParameterVectorDestination)
    assert isinstance(params["POINTS"], QgsProcessingParameterFileDestination)
    assert params["POINTS"].defaultFileExtension() == "points"
    assert params["REPORT"].defaultFileExtension() == "json"
    assert isinstance(params["TRANSFORM"], QgsProcessingParameterEnum)
    assert params["TRANSFORM"].options() == [
        "auto (cross-validated choice)", "shift", "affine", "polynomial 2", "polynomial 3",
        "thin-plate spline"]
    assert [o.split(" ")[0] for o in params["MOVING_MODALITY"].options()] == [
        "auto", "optical", "sar", "nir", "swir", "thermal", "infrared", "depth", "map", "night"]
    assert params["RESAMPLING"].options()[params["RESAMPLING"].defaultValue()] == "cubic"
    outputs = {o.name() for o in alg.outputDefinitions()}
    assert {"OUTPUT", "GCPS", "POINTS", "REPORT", "RMSE_PX", "N_GCPS", "TRANSFORM", "VERDICT",
            "SHIFT_X_PX", "SHIFT_Y_PX", "STATUS", "VERDICT_REASONS", "VERDICT_WARNINGS",
            "ALREADY_ALIGNED", "APPLIED", "TILE_MAP"} <= outputs
    help_text = alg.shortHelpString()
    for word in ("Quality verdict", "refused", "already aligned", "tiles.geojson", "Strict", "cloud screen"):
        assert word in help_text, word


def test_cli_words_accepted_and_bad_words_rejected(plugin, tmp_path):
    from qgis.core import QgsProcessingContext

    from qgis_helpers import write_tif
    import numpy as np

    ref = write_tif(tmp_path / "r.tif", np.zeros((8, 8), np.uint8), (0, 1, 0, 8, 0, -1))
    alg = QgsApplication.processingRegistry().createAlgorithmById("ufm:coregister")
    ctx = QgsProcessingContext()
    base = {"MOVING": ref, "REFERENCE": ref, "OUTPUT": str(tmp_path / "o.tif")}
    ok, msg = alg.checkParameterValues({**base, "MATCHER": "classical", "TRANSFORM": "poly2"}, ctx)
    assert ok, msg
    ok, msg = alg.checkParameterValues({**base, "TRANSFORM": 3}, ctx)
    assert ok, msg
    ok, msg = alg.checkParameterValues({**base, "TRANSFORM": "spline-ish"}, ctx)
    assert not ok and "spline-ish" in msg and "tps" in msg


def test_can_execute_reports_missing_engine(plugin, use_engine, monkeypatch, tmp_path):
    alg = QgsApplication.processingRegistry().createAlgorithmById("ufm:coregister")
    use_engine("")
    monkeypatch.setenv("PATH", str(tmp_path))  # no ufm-coreg anywhere
    ok, message = alg.canExecute()
    assert ok is False
    assert "ufm-coreg" in message and "UFM_COREG_EXECUTABLE" in message and "pip install" in message

    use_engine(str(tmp_path / "does-not-exist" / "ufm-coreg"))
    ok, message = alg.canExecute()
    assert ok is False and "provider setting" in message


def test_can_execute_with_engine(plugin, fake_engine):
    alg = QgsApplication.processingRegistry().createAlgorithmById("ufm:coregister")
    ok, message = alg.canExecute()
    assert ok is True, message
