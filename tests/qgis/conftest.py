"""Fixtures for the QGIS tests: a headless QGIS with Processing and the ufm provider.

These tests run under the Python QGIS is built for (Debian: ``/usr/bin/python3``), not the project
venv; ``tests/test_qgis_suite.py`` runs them from the venv in a subprocess:

    QT_QPA_PLATFORM=offscreen /usr/bin/python3 -m pytest tests/qgis -q -p no:cacheprovider \
        --confcutdir=tests/qgis

(``--confcutdir`` keeps tests/conftest.py, which imports the engine package, out of QGIS's Python;
the tests also pass without it.)

The engine is found through ``UFM_COREG_EXECUTABLE`` (else the repository's ``.venv/bin/ufm-coreg``,
else ``ufm-coreg`` on PATH). Under a Python without QGIS every test module skips itself.
"""
from __future__ import annotations

import gc
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
REPO = Path(__file__).resolve().parents[2]
PLUGIN_ROOT = REPO / "qgis_plugin"
FAKE_ENGINE = Path(__file__).with_name("fake_engine.py")

try:  # the venv has no QGIS: the test modules skip themselves with importorskip
    import qgis.core  # noqa: F401

    HAVE_QGIS = True
except ImportError:
    HAVE_QGIS = False

_STATE: dict = {}


def _start_qgis():
    """One QgsApplication for the session, with Processing initialised and the plugin loaded."""
    if "app" in _STATE:
        return _STATE
    # keep QGIS's settings of this run away from the user's profile
    cfg = tempfile.mkdtemp(prefix="ufm-qgis-test-cfg-")
    os.environ["XDG_CONFIG_HOME"] = cfg
    os.environ.setdefault("XDG_RUNTIME_DIR", cfg)
    from qgis.core import QgsApplication

    app = QgsApplication([], False)
    app.initQgis()
    plugins = os.path.join(QgsApplication.pkgDataPath(), "python", "plugins")
    if plugins not in sys.path:
        sys.path.append(plugins)
    from processing.core.Processing import Processing

    Processing.initialize()
    if str(PLUGIN_ROOT) not in sys.path:
        sys.path.insert(0, str(PLUGIN_ROOT))
    import ufm_coreg_qgis

    plugin = ufm_coreg_qgis.classFactory(None)
    plugin.initProcessing()
    _STATE.update(app=app, plugin=plugin, cfg=cfg)
    return _STATE


@pytest.fixture(scope="session")
def qgis_session():
    if not HAVE_QGIS:
        pytest.skip("qgis is not importable in this Python; run tests/qgis with /usr/bin/python3")
    state = _start_qgis()
    yield state
    # release everything QGIS-owned before exitQgis (a live layer or dataset crashes the exit)
    from qgis.core import QgsProject

    QgsProject.instance().clear()
    plugin = state.get("plugin")
    if plugin is not None:
        plugin.unload()
    gc.collect()
    state["app"].exitQgis()
    shutil.rmtree(state["cfg"], ignore_errors=True)


@pytest.fixture
def plugin(qgis_session):
    return qgis_session["plugin"]


def _real_engine() -> str | None:
    value = os.environ.get("UFM_COREG_EXECUTABLE")
    if value:
        return value
    venv = REPO / ".venv" / "bin" / "ufm-coreg"
    if venv.exists():
        return str(venv)
    return shutil.which("ufm-coreg")


@pytest.fixture(scope="session")
def real_engine():
    """The real engine's path; tests that need it skip when no engine is installed at all."""
    path = _real_engine()
    if not path:
        pytest.skip("no ufm-coreg engine: set UFM_COREG_EXECUTABLE (tests/test_qgis_suite.py sets it "
                    "to the venv's ufm-coreg)")
    return path


@pytest.fixture
def use_engine(qgis_session, monkeypatch):
    """Point the provider at an engine for one test: ``use_engine(path)``; restores afterwards."""
    from processing.core.ProcessingConfig import ProcessingConfig

    sys.path.insert(0, str(PLUGIN_ROOT))
    from ufm_coreg_qgis.settings import ENGINE_SETTING

    setting = ProcessingConfig.settings[ENGINE_SETTING]
    old = setting.value

    def _use(path):
        setting.value = str(path) if path else ""  # in memory only (never .save() in tests)
        monkeypatch.delenv("UFM_COREG_EXECUTABLE", raising=False)
        return path

    yield _use
    setting.value = old


@pytest.fixture
def fake_engine(tmp_path, use_engine, monkeypatch):
    """A wrapper script running fake_engine.py with this Python; returns a helper object."""
    wrapper = tmp_path / "bin" / "ufm-coreg"
    wrapper.parent.mkdir()
    wrapper.write_text(f"#!/bin/sh\nexec '{sys.executable}' '{FAKE_ENGINE}' \"$@\"\n")
    wrapper.chmod(0o755)
    log = tmp_path / "fake_argv.jsonl"
    monkeypatch.setenv("FAKE_UFM_LOG", str(log))

    class Fake:
        path = wrapper
        log_path = log

        @staticmethod
        def mode(name):
            monkeypatch.setenv("FAKE_UFM_MODE", name)

        @staticmethod
        def calls():
            import json

            if not log.exists():
                return []
            return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]

    use_engine(wrapper)
    return Fake


def data_root() -> Path | None:
    env = os.environ.get("UFM_COREG_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    return root if root.is_dir() else None


@pytest.fixture(scope="session")
def shared_data():
    root = data_root()
    if root is None:
        pytest.skip("../shared/data is absent (set UFM_COREG_DATA to the shared data folder to run this test)")
    return root
