"""Execute every notebook in notebooks/ on small inputs so that none can silently rot.

Each notebook runs top to bottom in a fresh kernel of *this* interpreter (a throw-away kernelspec
pointing at ``sys.executable``), with a per-cell timeout. The notebooks hold their own assertions
(recovered shifts, RMSE bounds, files written); a failing assertion or any exception fails the test
with the cell's source and traceback. Environment for the kernel:

- ``UFM_COREG_NOTEBOOK_FAST=1``: the notebooks pick small inputs (small demo scene, few steps);
- ``UFM_COREG_NOTEBOOK_OUT``: a temporary folder for everything they write (nothing lands in the repo).

Notebooks 02 and 03 need the shared data folder (``shared_data`` fixture: skipped with a reason when
absent); 01 needs nothing.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

ROOT = Path(__file__).resolve().parent.parent
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
#: notebooks that read the shared data folder (skipped without it): Sentinel-1/2 chips, SRIF
NEEDS_DATA = {"02-sar-to-optical.ipynb", "03-finetune-new-sensor.ipynb"}
CELL_TIMEOUT_S = int(os.environ.get("UFM_COREG_NOTEBOOK_CELL_TIMEOUT", "420"))


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory):
    """A kernelspec that starts ipykernel with the interpreter running the tests."""
    d = tmp_path_factory.mktemp("jupyter")
    kdir = d / "kernels" / "ufm-coreg-test"
    kdir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "ufm-coreg tests", "language": "python"}
    (kdir / "kernel.json").write_text(json.dumps(spec))
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = str(d) + (os.pathsep + old if old else "")
    yield "ufm-coreg-test"
    if old is None:
        os.environ.pop("JUPYTER_PATH", None)
    else:
        os.environ["JUPYTER_PATH"] = old


def test_notebooks_present_and_stripped():
    names = [p.name for p in NOTEBOOKS]
    assert names == ["01-quickstart.ipynb", "02-sar-to-optical.ipynb", "03-finetune-new-sensor.ipynb"]
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code, f"{p.name} has no code cells"
        assert all(not c.get("outputs") and c.get("execution_count") is None for c in code), (
            f"{p.name} is stored with outputs; strip them (the figures live in docs/img)")
        assert p.stat().st_size < 100_000
        src = "\n".join(c.source for c in code)
        assert "assert " in src, f"{p.name} checks nothing"
        # public API only: no private modules of the package
        for private in ("ufm_coreg.demo", "ufm_coreg.geo", "ufm_coreg.model", "ufm_coreg.train",
                        "ufm_coreg.matching.classical", "ufm_coreg.cli"):
            assert private not in src, f"{p.name} uses {private}; notebooks use the public API only"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, kernel_name, tmp_path, monkeypatch, request):
    if path.name in NEEDS_DATA:
        data = request.getfixturevalue("shared_data")
        monkeypatch.setenv("UFM_COREG_DATA", str(data))
    monkeypatch.setenv("UFM_COREG_NOTEBOOK_FAST", "1")
    monkeypatch.setenv("UFM_COREG_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, kernel_name=kernel_name, timeout=CELL_TIMEOUT_S, allow_errors=False,
        resources={"metadata": {"path": str(NB_DIR)}},
    )
    t0 = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as exc:
        pytest.fail(f"{path.name} failed:\n{exc}", pytrace=False)
    elapsed = time.perf_counter() - t0
    print(f"{path.name}: {elapsed:.1f} s")
    # every notebook draws at least one figure, and its outputs stay small
    pngs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
            if "image/png" in o.get("data", {})]
    assert pngs, f"{path.name} displayed no figure"
    assert all(len(o["data"]["image/png"]) < 1_000_000 for o in pngs)
