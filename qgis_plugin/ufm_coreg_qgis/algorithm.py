"""The Processing algorithm ``ufm:coregister``: parameters -> engine command line -> outputs.

The algorithm is a translator (DESIGN.md: front ends only translate): it turns its parameters into
a ``ufm-coreg coregister`` command line, runs it through :mod:`.engine` (a subprocess, never an
import: QGIS's Python must not load the engine's torch/rasterio/GDAL), relays progress to the
feedback object and returns the output paths and the engine's summary, whose quality verdict
(aligned / aligned-with-warnings / refused, with reasons, warnings and suggestions) goes to the log.
"""
from __future__ import annotations

import os
import re

from qgis.core import (
    QgsProcessing,
    QgsProcessingAlgorithm,
    QgsProcessingException,
    QgsProcessingOutputBoolean,
    QgsProcessingOutputFile,
    QgsProcessingOutputNumber,
    QgsProcessingOutputString,
    QgsProcessingParameterBand,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterDefinition,
    QgsProcessingParameterEnum,
    QgsProcessingParameterFileDestination,
    QgsProcessingParameterNumber,
    QgsProcessingParameterRasterDestination,
    QgsProcessingParameterRasterLayer,
    QgsProcessingParameterVectorDestination,
)
from qgis.PyQt.QtCore import QCoreApplication, QUrl
from qgis.PyQt.QtGui import QIcon

from . import engine
from .settings import configured_engine

PLUGIN_DIR = os.path.dirname(__file__)
ICON_PATH = os.path.join(PLUGIN_DIR, "icon.svg")
HELP_PATH = os.path.join(PLUGIN_DIR, "help", "coregister.html")

#: (CLI value, label shown in the dialog); the CLI value is also accepted in processing.run
MODALITIES = [
    ("auto", "auto (guess from the file)"),
    ("optical", "optical"),
    ("sar", "sar"),
    ("nir", "nir"),
    ("swir", "swir"),
    ("thermal", "thermal"),
    ("infrared", "infrared"),
    ("depth", "depth"),
    ("map", "map"),
    ("night", "night"),
]
TRANSFORMS = [
    ("auto", "auto (cross-validated choice)"),
    ("shift", "shift"),
    ("affine", "affine"),
    ("poly2", "polynomial 2"),
    ("poly3", "polynomial 3"),
    ("tps", "thin-plate spline"),
]
RESAMPLINGS = [("nearest", "nearest"), ("bilinear", "bilinear"), ("cubic", "cubic"), ("lanczos", "lanczos")]
MATCHERS = [("auto", "auto"), ("ufm", "ufm (learned)"), ("classical", "classical (phase correlation)")]
DEVICES = [("auto", "auto"), ("cpu", "cpu"), ("cuda", "cuda")]
#: layouts of a product's quality band (the engine's --moving-qa-type / --reference-qa-type)
QA_TYPES = [
    ("auto", "auto (from the file name)"),
    ("landsat-bqa", "Landsat-8 Level-1 BQA (pre-collection or Collection 1)"),
    ("landsat-bqa-pre", "Landsat-8 BQA, pre-collection"),
    ("landsat-bqa-c1", "Landsat-8 BQA, Collection 1"),
    ("landsat-qa-pixel", "Landsat Collection 2 QA_PIXEL"),
    ("s2-scl", "Sentinel-2 L2A scene classification (SCL)"),
    ("s2-qa60", "Sentinel-2 L1C cloud mask (QA60)"),
]

ENUMS = {
    "MOVING_MODALITY": MODALITIES,
    "REFERENCE_MODALITY": MODALITIES,
    "TRANSFORM": TRANSFORMS,
    "RESAMPLING": RESAMPLINGS,
    "MATCHER": MATCHERS,
    "DEVICE": DEVICES,
    "MOVING_QA_TYPE": QA_TYPES,
    "REFERENCE_QA_TYPE": QA_TYPES,
}
ENUM_DEFAULTS = {"RESAMPLING": 2}  # cubic; every other enum defaults to its first entry ("auto")


def tr(text: str) -> str:
    return QCoreApplication.translate("UfmCoregister", text)


class _Adapter:
    """QgsProcessingFeedback -> the bridge's small Feedback protocol."""

    def __init__(self, feedback):
        self.feedback = feedback
        self._text = None
        self.shown = set()  # info/warning texts already in the log (not repeated from the summary)

    def progress(self, percent, message):
        if message and message != self._text:
            self._text = message
            self.feedback.setProgressText(str(message))
        self.feedback.setProgress(float(percent))

    def info(self, message):
        self.shown.add(message)
        self.feedback.pushInfo(message)

    def warning(self, message):
        self.shown.add(message)
        self.feedback.pushWarning(message)

    def error(self, message):
        self.feedback.reportError(message, False)

    def debug(self, message):
        self.feedback.pushDebugInfo(message)

    def is_cancelled(self):
        return self.feedback.isCanceled()


class CoregisterAlgorithm(QgsProcessingAlgorithm):
    """Co-register a moving raster onto a reference raster with the ufm-coreg engine."""

    MOVING = "MOVING"
    MOVING_BAND = "MOVING_BAND"
    MOVING_MODALITY = "MOVING_MODALITY"
    REFERENCE = "REFERENCE"
    REFERENCE_BAND = "REFERENCE_BAND"
    REFERENCE_MODALITY = "REFERENCE_MODALITY"
    TRANSFORM = "TRANSFORM"
    RESAMPLING = "RESAMPLING"
    MATCHER = "MATCHER"
    TILE_SIZE = "TILE_SIZE"
    MAX_TILES = "MAX_TILES"
    DEVICE = "DEVICE"
    MOVING_QA = "MOVING_QA"
    MOVING_QA_TYPE = "MOVING_QA_TYPE"
    REFERENCE_QA = "REFERENCE_QA"
    REFERENCE_QA_TYPE = "REFERENCE_QA_TYPE"
    CLOUD_SCREEN = "CLOUD_SCREEN"
    STRICT = "STRICT"
    OUTPUT = "OUTPUT"
    GCPS = "GCPS"
    POINTS = "POINTS"
    REPORT = "REPORT"

    # ---------------------------------------------------------------- identity
    def name(self):
        return "coregister"

    def displayName(self):
        return tr("Co-register with UFM")

    def group(self):
        return tr("Co-registration")

    def groupId(self):
        return "coregistration"

    def tags(self):
        return tr("coregistration,co-registration,registration,georeferencing,alignment,shift,gcp,"
                  "sar,optical,multimodal,ufm,matching").split(",")

    def icon(self):
        return QIcon(ICON_PATH)

    def createInstance(self):
        return CoregisterAlgorithm()

    def helpUrl(self):
        return QUrl.fromLocalFile(HELP_PATH).toString()

    def shortDescription(self):
        return tr("Aligns a raster onto a reference raster of another sensor (SAR, optical, NIR, "
                  "SWIR, ...) with automatic tie points and writes the aligned raster.")

    def shortHelpString(self):
        # QGIS's help panel turns every newline into a line break: keep the source wrapped, the
        # text not
        return re.sub(r"\s*\n\s*", " ", _SHORT_HELP).strip()

    # ---------------------------------------------------------------- parameters
    def initAlgorithm(self, config=None):
        self.addParameter(QgsProcessingParameterRasterLayer(
            self.MOVING, tr("Moving raster (the one to align)")))
        # optional so that scripts may leave them out (an unset band parameter is otherwise
        # rejected even with a default); empty means band 1
        self.addParameter(QgsProcessingParameterBand(
            self.MOVING_BAND, tr("Moving band (empty: band 1)"), 1, self.MOVING, True))
        self.addParameter(self._enum(self.MOVING_MODALITY, tr("Moving modality")))
        self.addParameter(QgsProcessingParameterRasterLayer(
            self.REFERENCE, tr("Reference raster (correct georeferencing)")))
        self.addParameter(QgsProcessingParameterBand(
            self.REFERENCE_BAND, tr("Reference band (empty: band 1)"), 1, self.REFERENCE, True))
        self.addParameter(self._enum(self.REFERENCE_MODALITY, tr("Reference modality")))
        self.addParameter(self._enum(self.TRANSFORM, tr("Transform")))
        self.addParameter(self._enum(self.RESAMPLING, tr("Resampling")))

        advanced = [
            self._enum(self.MATCHER, tr("Matcher")),
            QgsProcessingParameterNumber(
                self.TILE_SIZE, tr("Tile size in pixels (0 = engine default)"),
                QgsProcessingParameterNumber.Integer, 0, False, 0, 16384),
            QgsProcessingParameterNumber(
                self.MAX_TILES, tr("Maximum number of tiles (0 = engine default)"),
                QgsProcessingParameterNumber.Integer, 0, False, 0, 100000),
            self._enum(self.DEVICE, tr("Device")),
            QgsProcessingParameterRasterLayer(
                self.MOVING_QA, tr("Moving quality band (Landsat BQA/QA_PIXEL, Sentinel-2 SCL/QA60)"),
                None, True),
            self._enum(self.MOVING_QA_TYPE, tr("Moving quality band type")),
            QgsProcessingParameterRasterLayer(
                self.REFERENCE_QA, tr("Reference quality band (Landsat BQA/QA_PIXEL, Sentinel-2 SCL/QA60)"),
                None, True),
            self._enum(self.REFERENCE_QA_TYPE, tr("Reference quality band type")),
            QgsProcessingParameterBoolean(
                self.CLOUD_SCREEN, tr("Built-in cloud screen (optical data without a quality band)"),
                False, False),
            QgsProcessingParameterBoolean(
                self.STRICT, tr("Strict: refuse on any quality warning"), False, False),
        ]
        for param in advanced:
            param.setFlags(param.flags() | QgsProcessingParameterDefinition.FlagAdvanced)
            if param.name() in _PARAM_HELP:
                param.setHelp(tr(_PARAM_HELP[param.name()]))
            self.addParameter(param)

        self.addParameter(QgsProcessingParameterRasterDestination(self.OUTPUT, tr("Aligned raster")))
        self.addParameter(QgsProcessingParameterVectorDestination(
            self.GCPS, tr("Tie points (GCPs) with residuals"), QgsProcessing.TypeVectorPoint,
            None, True, False))
        self.addParameter(QgsProcessingParameterFileDestination(
            self.POINTS, tr("QGIS georeferencer GCP file (.points)"), tr("QGIS GCP files (*.points)"),
            None, True, False))
        self.addParameter(QgsProcessingParameterFileDestination(
            self.REPORT, tr("Report (JSON)"), tr("JSON files (*.json)"), None, True, False))

        self.addOutput(QgsProcessingOutputString("STATUS", tr("Engine status")))
        self.addOutput(QgsProcessingOutputString("VERDICT", tr("Quality verdict")))
        self.addOutput(QgsProcessingOutputString("VERDICT_REASONS", tr("Reasons of the verdict")))
        self.addOutput(QgsProcessingOutputString("VERDICT_WARNINGS", tr("Warnings of the verdict")))
        self.addOutput(QgsProcessingOutputBoolean(
            "ALREADY_ALIGNED", tr("Already aligned (the identity was applied)")))
        self.addOutput(QgsProcessingOutputString(
            "APPLIED", tr("Correction applied (fitted, identity or none)")))
        self.addOutput(QgsProcessingOutputFile("TILE_MAP", tr("Per-tile map (GeoJSON)")))
        self.addOutput(QgsProcessingOutputString("TRANSFORM", tr("Fitted transform")))
        self.addOutput(QgsProcessingOutputNumber("N_GCPS", tr("Number of GCPs used")))
        self.addOutput(QgsProcessingOutputNumber("RMSE_PX", tr("GCP residual RMSE (pixels)")))
        self.addOutput(QgsProcessingOutputNumber("SHIFT_X_PX", tr("Shift x (pixels)")))
        self.addOutput(QgsProcessingOutputNumber("SHIFT_Y_PX", tr("Shift y (pixels)")))

    def _enum(self, name, label):
        options = ENUMS[name]
        return QgsProcessingParameterEnum(
            name, label, [lbl for _, lbl in options], False, ENUM_DEFAULTS.get(name, 0), False)

    def _qa_args(self, parameters, context, feedback):
        """``--moving-qa PATH [--moving-qa-type T]`` (and the reference's) for the set QA bands."""
        args = []
        for side, qa, qa_type in (("moving", self.MOVING_QA, self.MOVING_QA_TYPE),
                                  ("reference", self.REFERENCE_QA, self.REFERENCE_QA_TYPE)):
            kind = self._enum_value(parameters, qa_type, context)
            if parameters.get(qa) in (None, ""):
                if kind != "auto":
                    feedback.pushWarning(tr("{0} is set but no {1} quality band is given; it is ignored.")
                                         .format(qa_type, side))
                continue
            args += [f"--{side}-qa", self._raster_path(parameters, qa, context)]
            if kind != "auto":
                args += [f"--{side}-qa-type", kind]
        return args

    # ---------------------------------------------------------------- checks
    def canExecute(self):
        ok, message = engine.engine_status(configured_engine())
        return ok, message

    def checkParameterValues(self, parameters, context):
        # CLI words ("classical", "poly2") are accepted for the enums besides indexes
        converted = dict(parameters)
        for name, options in ENUMS.items():
            value = converted.get(name)
            if isinstance(value, str) and not value.strip().lstrip("-").isdigit() and value.strip():
                words = [v for v, _ in options]
                if value.strip().lower() not in words:
                    return False, tr("{0}: '{1}' is not one of {2}").format(name, value, ", ".join(words))
                converted[name] = words.index(value.strip().lower())
        return super().checkParameterValues(converted, context)

    def _enum_value(self, parameters, name, context):
        raw = parameters.get(name)
        words = [v for v, _ in ENUMS[name]]
        if isinstance(raw, str) and raw.strip().lower() in words:
            return raw.strip().lower()
        return words[self.parameterAsEnum(parameters, name, context)]

    # ---------------------------------------------------------------- run
    def processAlgorithm(self, parameters, context, feedback):
        command = engine.resolve_engine(configured_engine())
        if command is None:
            raise QgsProcessingException(engine.engine_status(configured_engine())[1])

        moving = self._raster_path(parameters, self.MOVING, context)
        reference = self._raster_path(parameters, self.REFERENCE, context)
        output = self.parameterAsOutputLayer(parameters, self.OUTPUT, context)
        gcps = self.parameterAsOutputLayer(parameters, self.GCPS, context)
        points = self.parameterAsFileOutput(parameters, self.POINTS, context)
        report = self.parameterAsFileOutput(parameters, self.REPORT, context)
        if not output:
            raise QgsProcessingException(tr("Choose a file for the aligned raster."))
        for path in (output, gcps, points, report):
            if path:
                os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)

        args = [
            "coregister", moving, reference, "-o", output,
            "--moving-band", str(self.parameterAsInt(parameters, self.MOVING_BAND, context) or 1),
            "--reference-band", str(self.parameterAsInt(parameters, self.REFERENCE_BAND, context) or 1),
            "--moving-modality", self._enum_value(parameters, self.MOVING_MODALITY, context),
            "--reference-modality", self._enum_value(parameters, self.REFERENCE_MODALITY, context),
            "--transform", self._enum_value(parameters, self.TRANSFORM, context),
            "--resampling", self._enum_value(parameters, self.RESAMPLING, context),
            "--matcher", self._enum_value(parameters, self.MATCHER, context),
            "--device", self._enum_value(parameters, self.DEVICE, context),
        ]
        tile_size = self.parameterAsInt(parameters, self.TILE_SIZE, context)
        if tile_size > 0:
            args += ["--tile-size", str(tile_size)]
        max_tiles = self.parameterAsInt(parameters, self.MAX_TILES, context)
        if max_tiles > 0:
            args += ["--max-tiles", str(max_tiles)]
        args += self._qa_args(parameters, context, feedback)
        if self.parameterAsBoolean(parameters, self.CLOUD_SCREEN, context):
            args.append("--cloud-screen")
        if self.parameterAsBoolean(parameters, self.STRICT, context):
            args.append("--strict")
        if report:
            args += ["--report", report]
        if points:
            args += ["--points", points]
        if gcps:
            args += ["--gcps", gcps]
        # the user already chose (and confirmed) these paths in QGIS
        args += ["--overwrite", "--progress", "json", "--json"]

        default_report = os.path.splitext(output)[0] + ".report.json"
        tile_map = engine.tile_map_path(report or default_report)
        guard = engine.OutputGuard([output, gcps, points, report or default_report, tile_map])
        tile_map_before = _mtime(tile_map)
        adapter = _Adapter(feedback)
        try:
            run = engine.run_engine(command + args, adapter)
        except engine.EngineCancelled as exc:
            feedback.pushInfo(tr("The ufm-coreg engine stopped (exit status {0}).").format(exc.exit_code))
            removed = guard.cleanup()
            if removed:
                feedback.pushInfo(tr("Removed partial outputs: {0}").format(", ".join(removed)))
            raise QgsProcessingException(tr("Cancelled by the user; no output was written.")) from exc
        except engine.EngineError as exc:
            if engine.refused_verdict(exc) is None:
                guard.cleanup()
                raise QgsProcessingException(str(exc)) from exc
            # refused: the verdict goes to the log; an explicitly requested report and its tile map
            # are the evidence of why, so they stay (a partial raster or GCP file does not)
            self._log_summary(exc.summary, feedback, adapter.shown)
            evidence = [p for p in (report, tile_map if report else None) if p and os.path.isfile(p)]
            guard.cleanup(keep=evidence)
            for path in evidence:
                feedback.pushInfo(tr("Kept for inspection: {0}").format(path))
            raise QgsProcessingException(str(exc)) from exc
        if feedback.isCanceled():  # cancelled just as the engine finished: keep the promise
            guard.cleanup()
            raise QgsProcessingException(tr("Cancelled by the user; no output was written."))

        summary = run.summary
        results = {self.OUTPUT: output}
        if gcps:
            results[self.GCPS] = gcps
            if context.willLoadLayerOnCompletion(gcps):  # dialog/model "open output file"
                from .styling import GcpLayerStyler

                context.layerToLoadOnCompletionDetails(gcps).setPostProcessor(GcpLayerStyler.create())
        if points:
            results[self.POINTS] = points
        results[self.REPORT] = report or summary.get("report") or (
            default_report if os.path.exists(default_report) else None)
        results.update(self._summary_outputs(summary))
        if _mtime(tile_map) not in (None, tile_map_before):  # written by this run
            results["TILE_MAP"] = tile_map
            feedback.pushInfo(tr("ufm-coreg: per-tile map (where matching worked): {0}").format(tile_map))
        self._log_summary(summary, feedback, adapter.shown)
        missing = [p for p in (output, gcps, points) if p and not os.path.exists(p)]
        if missing:
            raise QgsProcessingException(tr("The engine reported success but did not write {0}; "
                                            "check the engine version (ufm-coreg --version).")
                                         .format(", ".join(missing)))
        return results

    def _raster_path(self, parameters, name, context):
        layer = self.parameterAsRasterLayer(parameters, name, context)
        if layer is None:
            raise QgsProcessingException(self.invalidRasterError(parameters, name))
        if layer.providerType() != "gdal":
            raise QgsProcessingException(tr(
                "{0}: layer '{1}' comes from the '{2}' provider; ufm-coreg reads files only. "
                "Export it to a GeoTIFF first (Raster > Conversion > Translate).").format(
                    name, layer.name(), layer.providerType()))
        return layer.source()

    @staticmethod
    def _verdict(summary):
        """The summary's verdict as a dict with ``status`` (None if unknown), ``reasons``,
        ``warnings``, ``suggestions`` (lists of str), ``already_aligned`` (bool) and ``applied``
        (str or None); an engine that gives the verdict as one word gives only ``status``."""
        verdict = summary.get("verdict")
        if not isinstance(verdict, dict):
            verdict = {"status": verdict}
        out = {"status": verdict.get("status"), "already_aligned": bool(verdict.get("already_aligned")),
               "applied": verdict.get("applied")}
        for key in ("reasons", "warnings", "suggestions"):
            items = verdict.get(key) or []
            out[key] = [str(items)] if isinstance(items, str) else [str(i) for i in items]
        return out

    @classmethod
    def _summary_outputs(cls, summary):
        shift = summary.get("shift_px")
        sx = sy = None
        if isinstance(shift, (list, tuple)) and len(shift) == 2:
            sx, sy = shift
        elif isinstance(shift, dict):
            sx, sy = shift.get("x"), shift.get("y")
        verdict = cls._verdict(summary)
        return {
            "STATUS": summary.get("status"),
            "VERDICT": verdict["status"],
            "VERDICT_REASONS": "; ".join(verdict["reasons"]),
            "VERDICT_WARNINGS": "; ".join(verdict["warnings"]),
            "ALREADY_ALIGNED": verdict["already_aligned"],
            "APPLIED": verdict["applied"],
            "TRANSFORM": summary.get("transform"),
            "N_GCPS": summary.get("n_gcps"),
            "RMSE_PX": summary.get("rmse_px"),
            "SHIFT_X_PX": sx,
            "SHIFT_Y_PX": sy,
        }

    @classmethod
    def _log_summary(cls, summary, feedback, shown=()):
        """The summary and its verdict in the log: one line with the verdict and the fit, whether
        the correction was applied, each reason (info), each warning (warning) and each suggested
        next step (info, ``suggestion: ...``). Messages the engine already sent during the run
        (``shown``) are not repeated."""
        if not summary:
            feedback.pushWarning(tr("The engine printed no summary (--json); see the report."))
            return
        verdict = cls._verdict(summary)
        status = verdict["status"] or summary.get("status")
        parts = [f"verdict {status}"]
        if summary.get("transform") is not None:
            parts.append(f"transform {summary.get('transform')}")
        parts.append(f"{summary.get('n_gcps') or 0} GCPs")
        if summary.get("rmse_px") is not None:
            parts.append(f"RMSE {float(summary['rmse_px']):.3f} px")
        shift = summary.get("shift_px")
        if isinstance(shift, (list, tuple)) and len(shift) == 2 and None not in shift:
            parts.append(f"shift ({float(shift[0]):+.3f}, {float(shift[1]):+.3f}) px")
        feedback.pushInfo("ufm-coreg: " + ", ".join(parts))
        applied = verdict["applied"]
        if verdict["already_aligned"]:
            feedback.pushInfo(tr("ufm-coreg: already aligned: the fitted correction is not significant, "
                                 "the identity was applied (the pixels are unchanged)"))
        elif applied == "none" or status == "refused":
            feedback.pushInfo(tr("ufm-coreg: no correction applied: the verdict is refused and no "
                                 "raster was written"))
        elif applied == "identity":
            feedback.pushInfo(tr("ufm-coreg: the identity was applied"))
        elif applied is not None:
            feedback.pushInfo(tr("ufm-coreg: correction applied: the fitted {0}")
                              .format(summary.get("transform") or "transform"))
        for reason in verdict["reasons"]:
            if reason not in shown:
                feedback.pushInfo("ufm-coreg: reason: " + dialog_words(reason))
        for warning in verdict["warnings"]:
            if warning not in shown:
                feedback.pushWarning("ufm-coreg: " + dialog_words(warning))
        for suggestion in verdict["suggestions"]:
            feedback.pushInfo("ufm-coreg: suggestion: " + dialog_words(suggestion))


#: the engine's options that this algorithm has a parameter for -> the parameter's name in the dialog
OPTION_LABELS = {
    "--moving-band": "Moving band", "--reference-band": "Reference band",
    "--moving-modality": "Moving modality", "--reference-modality": "Reference modality",
    "--transform": "Transform", "--resampling": "Resampling", "--matcher": "Matcher",
    "--tile-size": "Tile size", "--max-tiles": "Maximum number of tiles", "--device": "Device",
    "--moving-qa": "Moving quality band", "--reference-qa": "Reference quality band",
    "--moving-qa-type": "Moving quality band type", "--reference-qa-type": "Reference quality band type",
    "--cloud-screen": "Built-in cloud screen", "--strict": "Strict",
}
_OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*[a-z0-9]")


def dialog_words(text):
    """The engine's advice with its command-line options named as this dialog's parameters
    (``--moving-band`` -> ``"Moving band"``); options the dialog has no parameter for stay."""
    return _OPTION.sub(lambda m: f'"{OPTION_LABELS[m.group(0)]}"' if m.group(0) in OPTION_LABELS
                       else m.group(0), str(text))


def _mtime(path):
    """Modification time of ``path`` in ns, or None when it is not a file."""
    try:
        return os.stat(path).st_mtime_ns if path and os.path.isfile(path) else None
    except OSError:
        return None


#: per-parameter help (the dialog's tooltips); the quality options of the engine (docs/trust.md)
_PARAM_HELP = {
    "MOVING_QA": "The quality band of the moving product (Landsat-8 BQA, Landsat Collection 2 "
                 "QA_PIXEL, Sentinel-2 SCL or QA60). Pixels it flags as cloud, cloud shadow, cirrus "
                 "or snow are not used for matching (ufm-coreg --moving-qa).",
    "MOVING_QA_TYPE": "The layout of the moving quality band; auto recognises it from the file name "
                      "(and, for Landsat-8 BQA, the MTL file next to it) (--moving-qa-type).",
    "REFERENCE_QA": "The quality band of the reference product, as for the moving raster "
                    "(--reference-qa).",
    "REFERENCE_QA_TYPE": "The layout of the reference quality band (--reference-qa-type).",
    "CLOUD_SCREEN": "For optical data without a quality band: masks bright (cloud-like) pixels, and "
                    "dark low-texture water on NIR/SWIR bands, of both images before matching. It "
                    "also flags other very bright surfaces (snow, sand, roofs) and ignores cloud "
                    "shadows; use a quality band when the product has one (--cloud-screen).",
    "STRICT": "Refuse the result when the quality verdict has any warning (few or clustered tie "
              "points, uneven residuals, ...): only a plain 'aligned' verdict writes a raster "
              "(--strict).",
}

_SHORT_HELP = """
<p>Aligns the <b>moving</b> raster onto the <b>reference</b> raster. Tie points are found
automatically between the two images, even of different sensors (SAR &harr; optical, NIR, SWIR,
thermal, maps, night-time imagery), a transform is fitted to them and the moving raster is
resampled onto the reference grid.</p>
<p>The work runs in the separate <i>ufm-coreg</i> engine (a Python package installed outside QGIS).
Set its location in <i>Settings &gt; Options &gt; Processing &gt; Providers &gt; UFM
co-registration</i>, or set the environment variable UFM_COREG_EXECUTABLE.</p>
<h3>Parameters</h3>
<dl>
<dt>Moving raster / Moving band</dt><dd>the raster whose georeferencing is wrong, and the band
(1-based) used for matching. All bands are written to the output.</dd>
<dt>Reference raster / Reference band</dt><dd>the raster whose georeferencing is trusted; the output
is written on its grid and in its CRS.</dd>
<dt>Modality</dt><dd>what each image shows (optical, sar, nir, swir, thermal, infrared, depth, map,
night); <i>auto</i> guesses from the data and file name. Setting it helps the learned matcher.</dd>
<dt>Transform</dt><dd><i>shift</i> (translation), <i>affine</i>, <i>polynomial 2/3</i> or
<i>thin-plate spline</i> (local distortions, needs many tie points). <i>auto</i> picks the
simplest one that cross-validation supports.</dd>
<dt>Resampling</dt><dd>how output pixel values are interpolated: nearest (class maps), bilinear,
cubic (default) or lanczos.</dd>
<dt>Matcher (advanced)</dt><dd><i>ufm</i> is the learned multi-modal matcher, <i>classical</i> a
fast phase-correlation matcher for same-sensor images, <i>auto</i> chooses from the modalities.</dd>
<dt>Tile size / Maximum tiles (advanced)</dt><dd>the overlap is matched tile by tile; larger tiles
tolerate larger misregistration, more tiles give more tie points but take longer. 0 keeps the
engine's defaults.</dd>
<dt>Device (advanced)</dt><dd>cpu, cuda (NVIDIA GPU) or auto.</dd>
<dt>Quality bands (advanced)</dt><dd>the QA band of each product (Landsat BQA or QA_PIXEL,
Sentinel-2 SCL or QA60) and its layout (<i>auto</i>: from the file name); clouds, cloud shadows,
cirrus and snow are then left out of the matching.</dd>
<dt>Built-in cloud screen (advanced)</dt><dd>for optical data without a QA band: masks bright,
cloud-like pixels (and water on NIR/SWIR bands). It cannot tell snow, sand or roofs from clouds.</dd>
<dt>Strict (advanced)</dt><dd>refuse the result on any quality warning; only a plain
<i>aligned</i> verdict writes a raster.</dd>
</dl>
<h3>Quality verdict</h3>
<p>Every run ends with a verdict: <i>aligned</i>, <i>aligned-with-warnings</i> (the raster is
written; the warnings say what to check) or <i>refused</i> (the tie points do not support a
trustworthy correction: the algorithm fails with the reason and writes no raster, no tie points and
no .points file; a report you asked for is still written, with a per-tile map
<code>&lt;report&gt;.tiles.geojson</code> showing where matching failed). When the fitted correction
is not significant the rasters are <i>already aligned</i>: the identity is applied and the pixels
are unchanged. The log lists the verdict, its reasons, warnings and suggested next steps.</p>
<h3>Outputs</h3>
<dl>
<dt>Aligned raster</dt><dd>GeoTIFF of the moving raster on the reference grid.</dd>
<dt>Tie points (optional)</dt><dd>a point layer (GeoPackage) with one point per GCP and its
residual, to inspect where the fit is good or bad.</dd>
<dt>.points file (optional)</dt><dd>the GCPs in the QGIS Georeferencer format, to review or edit
them there.</dd>
<dt>Report (optional)</dt><dd>the JSON report: transform, residual statistics and quality verdict.
</dd>
</dl>
<p>The verdict, transform, number of GCPs and residual RMSE are printed in the log and returned as
outputs (VERDICT, VERDICT_REASONS, VERDICT_WARNINGS, ALREADY_ALIGNED, APPLIED, TRANSFORM, N_GCPS,
RMSE_PX, SHIFT_X_PX, SHIFT_Y_PX, and TILE_MAP when a tile map was written). In scripts the choice
parameters also accept the command-line words, e.g.
<code>{'MATCHER': 'classical', 'TRANSFORM': 'shift'}</code>.</p>
"""
