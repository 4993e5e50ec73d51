#!/usr/bin/env python3
"""Render the "Co-register with UFM" dialog in a real QGIS window and save it as a PNG.

    python3 qgis_plugin/screenshot.py                       # -> docs/img/qgis-dialog.png
    python3 qgis_plugin/screenshot.py -o /tmp/dialog.png --advanced

It starts the QGIS desktop application (``qgis``) under a virtual X server (``xvfb-run``, from the
Debian packages ``qgis``, ``xvfb`` and ``xauth``) with a throw-away profile, loads the plugin from
this repository, adds two small example rasters to the project, opens the Processing dialog of
``ufm:coregister`` with ``processing.createAlgorithmDialog`` and grabs it. Needs no display and
changes nothing in the user's QGIS profile. Standard library only (the part that runs inside QGIS
uses QGIS's own Python).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DEFAULT_OUT = REPO / "docs" / "img" / "qgis-dialog.png"

INNER = r'''
import json, os, sys, traceback
import numpy as np
from osgeo import gdal, osr
from qgis.PyQt.QtCore import QTimer
from qgis.core import QgsApplication, QgsProject, QgsRasterLayer
import qgis.utils

CFG = json.loads(os.environ["UFM_SHOT_CONFIG"])


def finish(status):
    with open(CFG["status"], "w") as f:
        f.write(status)
    QgsProject.instance().clear()  # nothing to save: no "save project?" question on exit
    QgsProject.instance().setDirty(False)
    QTimer.singleShot(0, qgis.utils.iface.actionExit().trigger)


def example_rasters():
    """Two small georeferenced rasters so that the layer boxes show real names."""
    srs = osr.SpatialReference(); srs.ImportFromEPSG(32633)
    yy, xx = np.mgrid[0:128, 0:128]
    base = (np.sin(xx / 7.0) * np.cos(yy / 11.0) * 100 + 120).astype(np.uint8)
    paths = []
    for name, img in (("sentinel1_vv", base[::-1]), ("sentinel2_b04", base)):
        path = os.path.join(CFG["workdir"], name + ".tif")
        ds = gdal.GetDriverByName("GTiff").Create(path, 128, 128, 1, gdal.GDT_Byte)
        ds.SetGeoTransform((400000, 10, 0, 5000000, 0, -10)); ds.SetProjection(srs.ExportToWkt())
        ds.GetRasterBand(1).WriteArray(img); ds = None
        paths.append((name, path))
    return paths


def shoot():
    try:
        import processing
        layers = {}
        for name, path in example_rasters():
            layer = QgsRasterLayer(path, name)
            QgsProject.instance().addMapLayer(layer)
            layers[name] = layer
        dlg = processing.createAlgorithmDialog("ufm:coregister", {
            "MOVING": layers["sentinel1_vv"].id(), "REFERENCE": layers["sentinel2_b04"].id(),
            "MOVING_MODALITY": 2, "REFERENCE_MODALITY": 1})
        dlg.resize(CFG["width"], CFG["height"])
        dlg.show()

        def expand():
            # once the dialog is shown, through the Qt property: findChildren() with the Python
            # class QgsCollapsibleGroupBoxBasic returned no box here (QGIS 3.22), so the box stayed
            # collapsed
            from qgis.PyQt.QtWidgets import QGroupBox

            for box in dlg.findChildren(QGroupBox):
                if box.metaObject().className().startswith("QgsCollapsibleGroupBox"):
                    box.setProperty("collapsed", False)

        if CFG["advanced"]:
            QTimer.singleShot(500, expand)

        def grab():
            try:
                pixmap = dlg.grab()
                ok = pixmap.save(CFG["out"], "PNG")
                finish("ok %dx%d" % (pixmap.width(), pixmap.height()) if ok else "save failed")
            except Exception:
                finish("error\n" + traceback.format_exc())

        QTimer.singleShot(1500, grab)
    except Exception:
        finish("error\n" + traceback.format_exc())


try:
    sys.path.insert(0, CFG["plugin_parent"])
    assert qgis.utils.loadPlugin("ufm_coreg_qgis"), "could not import ufm_coreg_qgis"
    assert qgis.utils.startPlugin("ufm_coreg_qgis"), "could not start ufm_coreg_qgis"
    QTimer.singleShot(2000, shoot)
except Exception:
    finish("error\n" + traceback.format_exc())
'''


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--width", type=int, default=980)
    parser.add_argument("--height", type=int, default=980)
    parser.add_argument("--advanced", action="store_true", help="expand the advanced parameters")
    parser.add_argument("--timeout", type=int, default=240)
    args = parser.parse_args(argv)

    for tool in ("qgis", "xvfb-run"):
        if not shutil.which(tool):
            raise SystemExit(f"{tool} not found: apt-get install qgis xvfb xauth")
    out = args.output.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ufm-qgis-shot-") as tmp:
        tmp = Path(tmp)
        script = tmp / "inner.py"
        script.write_text(textwrap.dedent(INNER))
        status = tmp / "status.txt"
        config = {"out": str(out), "status": str(status), "workdir": str(tmp),
                  "plugin_parent": str(HERE), "width": args.width, "height": args.height,
                  "advanced": args.advanced}
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        # QGIS's embedded Python takes its prefix from the first "python3" on PATH: a pyenv or
        # virtualenv python3 there makes "import qgis" fail, so the system folders go first
        env["PATH"] = os.pathsep.join(["/usr/bin", "/bin", env.get("PATH", "")])
        env.update(UFM_SHOT_CONFIG=json.dumps(config), QT_QPA_PLATFORM="xcb",
                   XDG_RUNTIME_DIR=str(tmp), QGIS_CUSTOM_CONFIG_PATH=str(tmp / "profiles"))
        engine = REPO / ".venv" / "bin" / "ufm-coreg"
        if engine.exists():
            env.setdefault("UFM_COREG_EXECUTABLE", str(engine))
        cmd = ["xvfb-run", "-a", "-s", f"-screen 0 {args.width + 200}x{args.height + 200}x24",
               "qgis", "--nologo", "--noversioncheck", "--skipbadlayers",
               "--profiles-path", str(tmp / "profiles"), "--code", str(script)]
        log_path = tmp / "qgis.log"
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen(cmd, env=env, cwd=str(tmp), stdout=log_file, stderr=subprocess.STDOUT,
                                    start_new_session=True)
            deadline = time.monotonic() + args.timeout
            # QGIS is asked to quit once the picture is saved; stop it anyway when the status file
            # appears (or on timeout), since a desktop app may linger on exit
            while proc.poll() is None and time.monotonic() < deadline:
                if status.exists():
                    try:
                        proc.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        pass
                    break
                time.sleep(0.5)
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
        log = log_path.read_text(errors="replace")
        result = status.read_text() if status.exists() else "no status (QGIS did not run the script)"
    if not result.startswith("ok"):
        sys.stderr.write(log[-4000:] + "\n")
        raise SystemExit(f"screenshot failed: {result}")
    print(f"{out}: {result[3:]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
