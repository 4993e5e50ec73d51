"""Run the QGIS plugin tests (tests/qgis) under the Python QGIS is built for, from the venv suite.

QGIS's Python bindings live in the system Python (Debian: ``/usr/bin/python3`` with the packages
python3-qgis and python3-pytest), not in the project venv, so this test starts

    QT_QPA_PLATFORM=offscreen /usr/bin/python3 -m pytest tests/qgis -q -p no:cacheprovider \
        --confcutdir=tests/qgis

(``--confcutdir`` keeps the venv-side tests/conftest.py, which imports the engine, out of QGIS's
Python) with ``UFM_COREG_EXECUTABLE`` pointing at this venv's ``ufm-coreg`` (the real engine) and asserts
that it passed. It skips, with the reason, when that Python has no qgis module; under
``UFM_COREG_STRICT=1`` (CI) that skip is a failure (tests/conftest.py), and so is any test that skipped
inside the QGIS run. Set ``UFM_QGIS_PYTHON`` to use another QGIS Python.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
QGIS_PYTHON = os.environ.get("UFM_QGIS_PYTHON", "/usr/bin/python3")

pytestmark = [pytest.mark.qgis, pytest.mark.slow]


def _strict() -> bool:
    return os.environ.get("UFM_COREG_STRICT", "").strip().lower() not in ("", "0", "false", "no")


def _clean_env() -> dict:
    """The environment for QGIS's Python: nothing from this venv may leak into its imports."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP", "PYTEST_ADDOPTS")}
    env["QT_QPA_PLATFORM"] = "offscreen"
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _probe(code: str) -> bool:
    try:
        proc = subprocess.run([QGIS_PYTHON, "-c", code], capture_output=True, timeout=120,
                              env=_clean_env(), cwd="/")
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


def _venv_engine() -> Path:
    bindir = Path(sys.executable).parent
    for name in ("ufm-coreg", "ufm-coreg.exe"):
        if (bindir / name).exists():
            return bindir / name
    return REPO / ".venv" / "bin" / "ufm-coreg"


def test_qgis_plugin_suite():
    if not Path(QGIS_PYTHON).exists() or not _probe("import qgis.core"):
        pytest.skip(f"{QGIS_PYTHON} has no qgis module: install QGIS's Python bindings "
                    "(Debian/Ubuntu: apt-get install python3-qgis python3-pytest) to run tests/qgis")
    if not _probe("import pytest"):
        pytest.skip(f"{QGIS_PYTHON} has qgis but no pytest: apt-get install python3-pytest")
    engine = _venv_engine()
    assert engine.exists(), f"the venv's engine {engine} is missing: pip install -e . in the venv"
    env = _clean_env()
    env["UFM_COREG_EXECUTABLE"] = str(engine)
    proc = subprocess.run(
        [QGIS_PYTHON, "-m", "pytest", "tests/qgis", "-q", "-p", "no:cacheprovider",
         "--confcutdir=tests/qgis", "-rs", "-o", "addopts="],
        cwd=str(REPO), env=env, capture_output=True, text=True, timeout=900)
    output = proc.stdout + proc.stderr
    tail = output[-6000:]
    assert proc.returncode == 0, f"tests/qgis failed under {QGIS_PYTHON} (exit {proc.returncode}):\n{tail}"
    assert re.search(r"\d+ passed", output), tail
    assert not re.search(r"\d+ (failed|error)", output), tail
    # with the engine given, the real-engine tests must not have skipped for want of one
    assert "no ufm-coreg engine" not in output, tail
    assert "qgis is not importable" not in output, tail
    if _strict():
        # the inner run is a pytest of its own: its skips ("-rs" lists them) do not reach this run's hooks
        assert not re.search(r"\d+ skipped", output), f"tests/qgis skipped tests under UFM_COREG_STRICT=1:\n{tail}"
