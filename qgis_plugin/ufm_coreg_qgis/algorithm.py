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
    QgsProcessingOutputLayerDefinition,
    QgsProcessingOutputNumber,
    QgsProcessingOutputString,
    QgsProcessingParameterBand,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterDefinition,
    QgsProcessingParameterDistance,
    QgsProcessingParameterEnum,
    QgsProcessingParameterFileDestination,
    QgsProcessingParameterNumber,
    QgsProcessingParameterRasterDestination,
    QgsProcessingParameterRasterLayer,
    QgsProcessingParameterString,
    QgsProcessingParameterVectorDestination,
    QgsProperty,
)
from qgis.PyQt.QtCore import QCoreApplication, QUrl, QVariant
from qgis.PyQt.QtGui import QIcon

from . import engine
from .settings import configured_engine
from .texts import OPTION_LABELS, PARAM_HELP, SHORT_HELP, dialog_words, verdict_text  # noqa: F401 (re-exported)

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
# every gdalwarp kernel the engine accepts (ufm_coreg.config.RESAMPLINGS); the first four keep their indices
RESAMPLINGS = [(k, k) for k in ("nearest", "bilinear", "cubic", "lanczos", "cubicspline", "average", "mode",
                                "max", "min", "med", "q1", "q3", "sum", "rms")]
MATCHERS = [("auto", "auto"), ("ufm", "ufm (learned)"), ("classical", "classical (phase correlation)"),
            ("sift", "sift (OpenCV keypoints)"), ("orb", "orb (OpenCV keypoints)"),
            ("akaze", "akaze (OpenCV keypoints)"), ("structural", "structural (oriented-gradient channels, SAR)")]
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

#: the classes --qa-classes can mask (the engine's default: cloud, cloud_shadow, cirrus, snow)
QA_CLASSES = [
    ("cloud", "cloud"),
    ("cloud_shadow", "cloud shadow"),
    ("cirrus", "cirrus"),
    ("snow", "snow"),
    ("water", "water"),
]
#: --min-quality: the lowest verdict whose result is written (optional: unset = the engine default)
MIN_QUALITIES = [
    ("aligned-with-warnings", "aligned-with-warnings (the engine default)"),
    ("aligned", "aligned (any warning refuses, as Strict)"),
]
#: extensions the engine's tile map may have (it writes GeoJSON whatever the name)
GEOJSON_SUFFIXES = (".geojson", ".json")

ENUMS = {
    "MOVING_MODALITY": MODALITIES,
    "REFERENCE_MODALITY": MODALITIES,
    "TRANSFORM": TRANSFORMS,
    "RESAMPLING": RESAMPLINGS,
    "MATCHER": MATCHERS,
    "DEVICE": DEVICES,
    "MOVING_QA_TYPE": QA_TYPES,
    "REFERENCE_QA_TYPE": QA_TYPES,
    "MIN_QUALITY": MIN_QUALITIES,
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
    MAX_SHIFT = "MAX_SHIFT"
    COARSE_SEARCH = "COARSE_SEARCH"
    ROTATION_SEARCH = "ROTATION_SEARCH"
    WORK_RESOLUTION = "WORK_RESOLUTION"
    DEVICE = "DEVICE"
    MATCHER_OPTIONS = "MATCHER_OPTIONS"
    MOVING_MASK = "MOVING_MASK"
    REFERENCE_MASK = "REFERENCE_MASK"
    MOVING_QA = "MOVING_QA"
    MOVING_QA_TYPE = "MOVING_QA_TYPE"
    REFERENCE_QA = "REFERENCE_QA"
    REFERENCE_QA_TYPE = "REFERENCE_QA_TYPE"
    QA_CLASSES = "QA_CLASSES"
    CLOUD_SCREEN = "CLOUD_SCREEN"
    MIN_QUALITY = "MIN_QUALITY"
    STRICT = "STRICT"
    MIN_CORRECTION = "MIN_CORRECTION"
    FORCE = "FORCE"
    OUTPUT = "OUTPUT"
    GCPS = "GCPS"
    POINTS = "POINTS"
    REPORT = "REPORT"
    TILE_MAP = "TILE_MAP"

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
        return re.sub(r"\s*\n\s*", " ", SHORT_HELP).strip()

    # ---------------------------------------------------------------- parameters
    def initAlgorithm(self, config=None):
        self.addParameter(QgsProcessingParameterRasterLayer(
            self.MOVING, tr("Moving raster (the one to align)")))
        # optional so that scripts may leave them out (an unset band parameter is otherwise
        # rejected even with a default); empty: the engine chooses the band from the band
        # descriptions (VV of a SAR stack, the red band B4 of a Sentinel-2/Landsat stack, else band 1)
        self.addParameter(QgsProcessingParameterBand(
            self.MOVING_BAND, tr("Moving band (empty: chosen from the band descriptions)"), None, self.MOVING, True))
        self.addParameter(self._enum(self.MOVING_MODALITY, tr("Moving modality")))
        self.addParameter(QgsProcessingParameterRasterLayer(
            self.REFERENCE, tr("Reference raster (correct georeferencing)")))
        self.addParameter(QgsProcessingParameterBand(
            self.REFERENCE_BAND, tr("Reference band (empty: chosen from the band descriptions)"), None,
            self.REFERENCE, True))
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
            QgsProcessingParameterNumber(
                self.MAX_SHIFT, tr("Maximum shift searched, in work pixels (empty: engine default)"),
                QgsProcessingParameterNumber.Double, None, True, 0.0),
            QgsProcessingParameterBoolean(
                self.COARSE_SEARCH, tr("Coarse search: find a large displacement on a coarse grid first"),
                True, False),
            QgsProcessingParameterBoolean(
                self.ROTATION_SEARCH, tr("Rotation search: also try the moving raster rotated by 90°, 180°, 270°"),
                False, False),
            QgsProcessingParameterDistance(
                self.WORK_RESOLUTION, tr("Work resolution, in reference CRS units (empty: the coarser "
                                         "raster's)"), None, self.REFERENCE, True, 0.0),
            self._enum(self.DEVICE, tr("Device")),
            QgsProcessingParameterString(
                self.MATCHER_OPTIONS, tr("Matcher options, KEY=VALUE separated by spaces (empty: engine "
                                         "defaults)"), None, False, True),
            QgsProcessingParameterRasterLayer(
                self.MOVING_MASK, tr("Moving mask raster (0 = masked, nonzero = valid)"), None, True),
            QgsProcessingParameterRasterLayer(
                self.REFERENCE_MASK, tr("Reference mask raster (0 = masked, nonzero = valid)"), None, True),
            QgsProcessingParameterRasterLayer(
                self.MOVING_QA, tr("Moving quality band (Landsat BQA/QA_PIXEL, Sentinel-2 SCL/QA60)"),
                None, True),
            self._enum(self.MOVING_QA_TYPE, tr("Moving quality band type")),
            QgsProcessingParameterRasterLayer(
                self.REFERENCE_QA, tr("Reference quality band (Landsat BQA/QA_PIXEL, Sentinel-2 SCL/QA60)"),
                None, True),
            self._enum(self.REFERENCE_QA_TYPE, tr("Reference quality band type")),
            QgsProcessingParameterEnum(
                self.QA_CLASSES, tr("Quality band classes to mask (empty: cloud, cloud shadow, cirrus, "
                                    "snow)"), [lbl for _, lbl in QA_CLASSES], True, None, True),
            QgsProcessingParameterBoolean(
                self.CLOUD_SCREEN, tr("Built-in cloud screen (optical data without a quality band)"),
                False, False),
            QgsProcessingParameterEnum(
                self.MIN_QUALITY, tr("Lowest verdict whose result is written (empty: engine default)"),
                [lbl for _, lbl in MIN_QUALITIES], False, None, True),
            QgsProcessingParameterBoolean(
                self.STRICT, tr("Strict: refuse on any quality warning"), False, False),
            QgsProcessingParameterNumber(
                self.MIN_CORRECTION, tr("Smallest correction applied, in work pixels (empty: engine "
                                        "default; 0: no minimum)"),
                QgsProcessingParameterNumber.Double, None, True, 0.0),
            QgsProcessingParameterBoolean(
                self.FORCE, tr("Force: write the result even when refused (the run still fails)"),
                False, False),
        ]
        for param in advanced:
            param.setFlags(param.flags() | QgsProcessingParameterDefinition.FlagAdvanced)
            if param.name() in PARAM_HELP:
                param.setHelp(tr(PARAM_HELP[param.name()]))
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
        tile_map = QgsProcessingParameterVectorDestination(
            self.TILE_MAP, tr("Per-tile map of where matching worked (GeoJSON)"),
            QgsProcessing.TypeVectorPolygon, None, True, False)
        tile_map.setHelp(tr(PARAM_HELP[self.TILE_MAP]))
        self.addParameter(tile_map)

        self.addOutput(QgsProcessingOutputString("STATUS", tr("Engine status")))
        self.addOutput(QgsProcessingOutputString("VERDICT", tr("Quality verdict")))
        self.addOutput(QgsProcessingOutputString("VERDICT_REASONS", tr("Reasons of the verdict")))
        self.addOutput(QgsProcessingOutputString("VERDICT_WARNINGS", tr("Warnings of the verdict")))
        self.addOutput(QgsProcessingOutputString(
            "VERDICT_REASON_CODES", tr("Codes of the reasons of the verdict (comma-separated)")))
        self.addOutput(QgsProcessingOutputString(
            "VERDICT_WARNING_CODES", tr("Codes of the warnings of the verdict (comma-separated)")))
        self.addOutput(QgsProcessingOutputBoolean(
            "ALREADY_ALIGNED", tr("Already aligned (the identity was applied)")))
        self.addOutput(QgsProcessingOutputString(
            "APPLIED", tr("Correction applied (fitted, identity or none)")))
        self.addOutput(QgsProcessingOutputString("TRANSFORM", tr("Fitted transform")))
        self.addOutput(QgsProcessingOutputNumber("N_GCPS", tr("Number of GCPs used")))
        self.addOutput(QgsProcessingOutputNumber("RMSE_PX", tr("GCP residual RMSE (pixels)")))
        self.addOutput(QgsProcessingOutputNumber("SHIFT_X_PX", tr("Shift x (pixels)")))
        self.addOutput(QgsProcessingOutputNumber("SHIFT_Y_PX", tr("Shift y (pixels)")))

    def _enum(self, name, label):
        options = ENUMS[name]
        return QgsProcessingParameterEnum(
            name, label, [lbl for _, lbl in options], False, ENUM_DEFAULTS.get(name, 0), False)

    # ---------------------------------------------------------------- checks
    def canExecute(self):
        ok, message = engine.engine_status(configured_engine())
        return ok, message

    def checkParameterValues(self, parameters, context):
        # CLI words ("classical", "poly2", "cloud,water") are accepted for the enums besides indexes
        converted = dict(parameters)
        for name, options in ENUMS.items():
            value = converted.get(name)
            if isinstance(value, str) and not value.strip().lstrip("-").isdigit() and value.strip():
                words = [v for v, _ in options]
                if value.strip().lower() not in words:
                    return False, tr("{0}: '{1}' is not one of {2}").format(name, value, ", ".join(words))
                converted[name] = words.index(value.strip().lower())
        try:
            classes = _enum_words(parameters.get(self.QA_CLASSES), QA_CLASSES)
        except ValueError as exc:
            return False, tr("{0}: {1}").format(self.QA_CLASSES, exc)
        if classes is not None:
            words = [v for v, _ in QA_CLASSES]
            converted[self.QA_CLASSES] = [words.index(c) for c in classes]
        # where the engine would reject the command line, say so before the run, in the dialog's words
        if _is_set(parameters.get(self.FORCE)) and _truthy(parameters.get(self.FORCE)) \
                and not _is_set(_static_output(parameters.get(self.OUTPUT))):
            return False, tr("Force writes the aligned raster even when the verdict is refused: choose "
                             "a file for the aligned raster (OUTPUT).")
        ok, message = super().checkParameterValues(converted, context)
        if not ok:
            return ok, message
        for name, label in ((self.MAX_SHIFT, "Maximum shift"), (self.WORK_RESOLUTION, "Work resolution")):
            value = parameters.get(name)
            if _is_set(value) and not isinstance(value, QgsProperty) \
                    and self.parameterAsDouble(parameters, name, context) <= 0:
                return False, tr("{0} ({1}) must be positive; leave it empty for the engine's default.") \
                    .format(label, name)
        quality = converted.get(self.MIN_QUALITY)
        if _is_set(quality) and not isinstance(quality, QgsProperty) and _truthy(parameters.get(self.STRICT)):
            if MIN_QUALITIES[self.parameterAsEnum(converted, self.MIN_QUALITY, context)][0] != "aligned":
                return False, tr("Strict refuses any warning, which contradicts 'Lowest verdict whose "
                                 "result is written' = aligned-with-warnings; unset one of them.")
        tile_map = _static_output(parameters.get(self.TILE_MAP))
        if _is_set(tile_map) and tile_map != QgsProcessing.TEMPORARY_OUTPUT:
            suffix = os.path.splitext(tile_map)[1].lower()
            if suffix and suffix not in GEOJSON_SUFFIXES:
                return False, tr("Per-tile map (TILE_MAP): the engine writes GeoJSON; give a file name "
                                 "ending in .geojson, not {0}.").format(os.path.basename(tile_map))
        seen = {}
        for name in (self.OUTPUT, self.GCPS, self.POINTS, self.REPORT, self.TILE_MAP):
            path = _static_output(parameters.get(name))
            if not _is_set(path) or path == QgsProcessing.TEMPORARY_OUTPUT:
                continue
            key = os.path.normcase(os.path.abspath(os.path.expanduser(path)))
            if key in seen:
                return False, tr("{0} and {1} are the same file ({2}); give different paths.").format(
                    seen[key], name, path)
            seen[key] = name
        return True, ""

    def _enum_value(self, parameters, name, context):
        """The CLI word of an enum parameter; None for an optional enum left empty."""
        raw = parameters.get(name)
        words = [v for v, _ in ENUMS[name]]
        if isinstance(raw, str) and raw.strip().lower() in words:
            return raw.strip().lower()
        definition = self.parameterDefinition(name)
        if not _is_set(raw) and definition is not None and definition.defaultValue() is None \
                and definition.flags() & QgsProcessingParameterDefinition.FlagOptional:
            return None
        return words[self.parameterAsEnum(parameters, name, context)]

    def _optional_number(self, parameters, name, context):
        """A number parameter's value as text for the command line, or None when it is empty."""
        raw = parameters.get(name)
        if not _is_set(raw):
            return None
        value = self.parameterAsDouble(parameters, name, context)
        return repr(float(value)) if value != int(value) else str(int(value))

    def _optional_raster(self, parameters, name, context):
        return self._raster_path(parameters, name, context) if _is_set(parameters.get(name)) else None

    def _qa_args(self, parameters, context, feedback):
        """``--moving-qa PATH [--moving-qa-type T]`` (and the reference's) for the set QA bands, and
        ``--qa-classes`` when classes are chosen and a quality band is given."""
        args = []
        for side, qa, qa_type in (("moving", self.MOVING_QA, self.MOVING_QA_TYPE),
                                  ("reference", self.REFERENCE_QA, self.REFERENCE_QA_TYPE)):
            kind = self._enum_value(parameters, qa_type, context)
            if not _is_set(parameters.get(qa)):
                if kind != "auto":
                    feedback.pushWarning(tr("{0} is set but no {1} quality band is given; it is ignored.")
                                         .format(qa_type, side))
                continue
            args += [f"--{side}-qa", self._raster_path(parameters, qa, context)]
            if kind != "auto":
                args += [f"--{side}-qa-type", kind]
        classes = self._qa_classes(parameters, context)
        if classes:
            if args:
                args += ["--qa-classes", ",".join(classes)]
            else:
                feedback.pushWarning(tr("{0} is set but no quality band is given; it is ignored.")
                                     .format(self.QA_CLASSES))
        return args

    def _qa_classes(self, parameters, context):
        """The chosen QA classes as CLI words in the engine's order ([] when none are chosen)."""
        raw = parameters.get(self.QA_CLASSES)
        try:
            words = _enum_words(raw, QA_CLASSES)
        except ValueError as exc:
            raise QgsProcessingException(f"{self.QA_CLASSES}: {exc}") from exc
        if words is None and _is_set(raw):  # an expression (models): let QGIS evaluate it
            options = [v for v, _ in QA_CLASSES]
            words = [options[i] for i in sorted(set(self.parameterAsEnums(parameters, self.QA_CLASSES, context)))]
        return words or []

    def _tile_map_output(self, parameters, context):
        """The TILE_MAP destination as a GeoJSON path (None when skipped). QGIS gives a temporary
        output (or a name without a suffix) the provider's default vector suffix, .gpkg; the engine
        writes GeoJSON, so such a path gets .geojson, and a layer to load on completion follows it."""
        path = self.parameterAsOutputLayer(parameters, self.TILE_MAP, context)
        if not path or path.lower().endswith(GEOJSON_SUFFIXES):
            return path or None
        geojson = os.path.splitext(path)[0] + ".geojson"
        layers = context.layersToLoadOnCompletion()
        if path in layers:
            layers[geojson] = layers.pop(path)
            context.setLayersToLoadOnCompletion(layers)
        return geojson

    def _matcher_options(self, parameters, context):
        """MATCHER_OPTIONS as a list of KEY=VALUE entries, one ``--matcher-option`` each
        (:func:`.engine.split_matcher_options`: a comma inside a value stays in it); an entry that is
        not KEY=VALUE is refused here, the names are checked by the engine."""
        text = self.parameterAsString(parameters, self.MATCHER_OPTIONS, context) or ""
        try:
            return engine.split_matcher_options(text)
        except ValueError as exc:
            raise QgsProcessingException(
                tr("Matcher options: '{0}' is not KEY=VALUE (e.g. max_side=none preset=pair "
                   "threshold=0.2)").format(exc)) from exc

    def build_command(self, parameters, context, feedback):
        """The engine's command line (without the program) and the output paths it names.

        Returns ``(args, paths)``: ``args`` is the ``coregister ...`` argument list, ``paths`` a dict
        with ``output``, ``gcps``, ``points``, ``report`` and ``tile_map`` (None when not asked for).
        Every optional parameter left empty adds no option, so that the engine's default applies.
        """
        moving = self._raster_path(parameters, self.MOVING, context)
        reference = self._raster_path(parameters, self.REFERENCE, context)
        output = self.parameterAsOutputLayer(parameters, self.OUTPUT, context)
        gcps = self.parameterAsOutputLayer(parameters, self.GCPS, context)
        points = self.parameterAsFileOutput(parameters, self.POINTS, context)
        report = self.parameterAsFileOutput(parameters, self.REPORT, context)
        tile_map = self._tile_map_output(parameters, context)
        if not output:
            raise QgsProcessingException(tr("Choose a file for the aligned raster."))

        args = [
            "coregister", moving, reference, "-o", output,
            "--moving-modality", self._enum_value(parameters, self.MOVING_MODALITY, context),
            "--reference-modality", self._enum_value(parameters, self.REFERENCE_MODALITY, context),
            "--transform", self._enum_value(parameters, self.TRANSFORM, context),
            "--resampling", self._enum_value(parameters, self.RESAMPLING, context),
            "--matcher", self._enum_value(parameters, self.MATCHER, context),
            "--device", self._enum_value(parameters, self.DEVICE, context),
        ]
        bands = []
        for name, flag in ((self.MOVING_BAND, "--moving-band"), (self.REFERENCE_BAND, "--reference-band")):
            band = self.parameterAsInt(parameters, name, context)
            if band:  # empty (0): the engine chooses from the band descriptions
                bands += [flag, str(band)]
        args[5:5] = bands
        tile_size = self.parameterAsInt(parameters, self.TILE_SIZE, context)
        if tile_size > 0:
            args += ["--tile-size", str(tile_size)]
        max_tiles = self.parameterAsInt(parameters, self.MAX_TILES, context)
        if max_tiles > 0:
            args += ["--max-tiles", str(max_tiles)]
        for name, flag in ((self.MAX_SHIFT, "--max-shift"), (self.WORK_RESOLUTION, "--work-resolution")):
            value = self._optional_number(parameters, name, context)
            if value is not None:
                args += [flag, value]
        if not self.parameterAsBoolean(parameters, self.COARSE_SEARCH, context):
            args += ["--coarse-search", "off"]
        if self.parameterAsBoolean(parameters, self.ROTATION_SEARCH, context):
            args += ["--rotation-search"]
        for item in self._matcher_options(parameters, context):
            args += ["--matcher-option", item]
        for name, flag in ((self.MOVING_MASK, "--moving-mask"), (self.REFERENCE_MASK, "--reference-mask")):
            path = self._optional_raster(parameters, name, context)
            if path:
                args += [flag, path]
        args += self._qa_args(parameters, context, feedback)
        if self.parameterAsBoolean(parameters, self.CLOUD_SCREEN, context):
            args.append("--cloud-screen")
        min_quality = self._enum_value(parameters, self.MIN_QUALITY, context)
        if min_quality is not None:
            args += ["--min-quality", min_quality]
        if self.parameterAsBoolean(parameters, self.STRICT, context):
            args.append("--strict")
        min_correction = self._optional_number(parameters, self.MIN_CORRECTION, context)
        if min_correction is not None:
            args += ["--min-correction", min_correction]
        if self.parameterAsBoolean(parameters, self.FORCE, context):
            args.append("--force")
        if report:
            args += ["--report", report]
        if points:
            args += ["--points", points]
        if gcps:
            args += ["--gcps", gcps]
        if tile_map:
            args += ["--tile-map", tile_map]
        # the user already chose (and confirmed) these paths in QGIS
        args += ["--overwrite", "--progress", "json", "--json"]
        paths = {"output": output, "gcps": gcps or None, "points": points or None,
                 "report": report or None, "tile_map": tile_map}
        return args, paths

    # ---------------------------------------------------------------- run
    def processAlgorithm(self, parameters, context, feedback):
        command = engine.resolve_engine(configured_engine())
        if command is None:
            raise QgsProcessingException(engine.engine_status(configured_engine())[1])

        args, paths = self.build_command(parameters, context, feedback)
        output, gcps, points, report = paths["output"], paths["gcps"], paths["points"], paths["report"]
        for path in paths.values():
            if path:
                os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)

        default_report = os.path.splitext(output)[0] + ".report.json"
        tile_map_asked = paths["tile_map"]
        # what the engine may write, for the cleanup after a failure or a cancel (which files it did
        # write, the run's summary says: its "outputs")
        guard = engine.OutputGuard([output, gcps, points, report or default_report,
                                    tile_map_asked or engine.tile_map_path(report or default_report)])
        adapter = _Adapter(feedback)
        try:
            run = engine.run_engine(command + args, adapter)
        except engine.EngineCancelled as exc:
            feedback.pushInfo(tr("The ufm-coreg engine stopped (exit status {0}).").format(exc.exit_code))
            removed = guard.cleanup()
            if removed:
                feedback.pushInfo(tr("Removed partial outputs: {0}").format(", ".join(removed)))
            raise QgsProcessingException(tr("Cancelled by the user; no output was written.")) from exc
        except engine.EngineProtocolError as exc:
            guard.cleanup()  # a summary this plugin cannot read: nothing the engine wrote is used
            raise QgsProcessingException(str(exc)) from exc
        except engine.EngineError as exc:
            verdict = engine.refused_verdict(exc)
            if verdict is None:
                guard.cleanup()
                raise QgsProcessingException(str(exc)) from exc
            self._log_summary(exc.summary, feedback, adapter.shown)
            written = _written(engine.declared_outputs(exc.summary), paths, default_report)
            if _forced(exc.summary):
                # --force: the engine wrote the result although it refused it, and exits 1; the run
                # fails as the command line does, and every file it wrote stays (that was the ask)
                kept = [p for p in written.values() if os.path.isfile(p)]
                guard.cleanup(keep=kept)
                for path in kept:
                    feedback.pushInfo(tr("Written because Force is set: {0}").format(path))
                reasons = verdict.get("reasons") or []
                raise QgsProcessingException(tr("refused: {0} (Force: the result was written anyway to "
                                                "{1}; check it before use)").format(
                    reasons[0] if reasons else "see the log", output)) from exc
            # refused: the verdict went to the log; the report and tile map the engine wrote are the
            # evidence of why, so they stay (a partial raster or GCP file does not)
            evidence = [p for kind, p in written.items() if kind in ("report", "tile_map") and os.path.isfile(p)]
            guard.cleanup(keep=evidence)
            for path in evidence:
                feedback.pushInfo(tr("Kept for inspection: {0}").format(path))
            raise QgsProcessingException(str(exc)) from exc
        if feedback.isCanceled():  # cancelled just as the engine finished: keep the promise
            guard.cleanup()
            raise QgsProcessingException(tr("Cancelled by the user; no output was written."))

        summary = run.summary
        written = _written(engine.declared_outputs(summary), paths, default_report)
        results = {self.OUTPUT: written.get("raster")}
        if gcps and "gcps" in written:
            results[self.GCPS] = gcps
            if context.willLoadLayerOnCompletion(gcps):  # dialog/model "open output file"
                from .styling import GcpLayerStyler

                context.layerToLoadOnCompletionDetails(gcps).setPostProcessor(GcpLayerStyler.create())
        if points and "points" in written:
            results[self.POINTS] = points
        results[self.REPORT] = written.get("report")
        results.update(self._summary_outputs(summary))
        if "tile_map" in written:  # written by this run: the summary lists it
            results[self.TILE_MAP] = written["tile_map"]
            feedback.pushInfo(tr("ufm-coreg: per-tile map (where matching worked): {0}").format(
                written["tile_map"]))
        self._log_summary(summary, feedback, adapter.shown)
        asked = (("raster", output), ("gcps", gcps), ("points", points), ("report", report),
                 ("tile_map", tile_map_asked))
        missing = [p for kind, p in asked if p and not (written.get(kind) == p and os.path.exists(p))]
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
        ``warnings``, ``suggestions`` (lists of the engine's messages), ``reason_texts``,
        ``warning_texts`` (the plugin's wording of each reason and warning from its code,
        :func:`.texts.verdict_text`, or None where the engine's message is shown),
        ``reason_codes``, ``warning_codes`` (the code of each, ``other`` where none is given),
        ``already_aligned`` (bool) and ``applied`` (str or None); an engine that gives the verdict as
        one word gives only ``status``."""
        verdict = summary.get("verdict")
        if not isinstance(verdict, dict):
            verdict = {"status": verdict}
        out = {"status": verdict.get("status"), "already_aligned": bool(verdict.get("already_aligned")),
               "applied": verdict.get("applied")}
        for key in ("reasons", "warnings", "suggestions"):
            items = verdict.get(key) or []
            out[key] = [str(items)] if isinstance(items, str) else [str(i) for i in items]
        for key, single in (("reasons", "reason"), ("warnings", "warning")):
            codes = verdict.get(single + "_codes")
            codes = list(codes) if isinstance(codes, (list, tuple)) else []
            codes = [c if isinstance(c, dict) else {} for c in codes[:len(out[key])]]
            codes += [{}] * (len(out[key]) - len(codes))  # a message without a code object
            out[single + "_codes"] = [str(c.get("code") or "other") for c in codes]
            out[single + "_texts"] = [verdict_text(c, tr) for c in codes]
        return out

    @staticmethod
    def _shown_as(messages, texts):
        """Each verdict message as shown: the plugin's wording where it has one, else the engine's."""
        return [text or message for message, text in zip(messages, texts)]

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
            "VERDICT_REASONS": "; ".join(cls._shown_as(verdict["reasons"], verdict["reason_texts"])),
            "VERDICT_WARNINGS": "; ".join(cls._shown_as(verdict["warnings"], verdict["warning_texts"])),
            "VERDICT_REASON_CODES": ",".join(verdict["reason_codes"]),
            "VERDICT_WARNING_CODES": ",".join(verdict["warning_codes"]),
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
        next step (info, ``suggestion: ...``). A reason or warning is in the plugin's words where its
        code has them (texts.VERDICT_TEXTS), else the engine's message with the dialog's parameter
        names. Messages the engine already sent during the run (``shown``) are not repeated."""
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
        elif status == "refused" and applied == "fitted":
            feedback.pushWarning(tr("ufm-coreg: forced: the verdict is refused, but the fitted {0} was "
                                    "applied and written (Force)").format(summary.get("transform") or "transform"))
        elif applied == "none" or status == "refused":
            feedback.pushInfo(tr("ufm-coreg: no correction applied: the verdict is refused and no "
                                 "raster was written"))
        elif applied == "identity":
            feedback.pushInfo(tr("ufm-coreg: the identity was applied"))
        elif applied is not None:
            feedback.pushInfo(tr("ufm-coreg: correction applied: the fitted {0}")
                              .format(summary.get("transform") or "transform"))
        for reason, text in zip(verdict["reasons"], verdict["reason_texts"]):
            if reason not in shown:
                feedback.pushInfo("ufm-coreg: reason: " + (text or dialog_words(reason)))
        for warning, text in zip(verdict["warnings"], verdict["warning_texts"]):
            if warning not in shown:
                feedback.pushWarning("ufm-coreg: " + (text or dialog_words(warning)))
        for suggestion in verdict["suggestions"]:
            feedback.pushInfo("ufm-coreg: suggestion: " + dialog_words(suggestion))


def _is_set(value):
    """Whether a raw parameter value is given (None, "", [] and a null QVariant are not)."""
    if value is None:
        return False
    if isinstance(value, str):
        return bool(value.strip())
    if isinstance(value, (list, tuple)):
        return bool(value)
    if isinstance(value, QVariant):
        return not value.isNull()
    return True


def _truthy(value):
    """A raw boolean parameter value (True, 1, "true", "yes"); an expression counts as unknown."""
    if isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes", "on")
    if isinstance(value, (QgsProperty, QVariant)) or value is None:
        return False
    return bool(value)


def _static_output(value):
    """The path a raw destination value names (str, QgsProcessingOutputLayerDefinition or a static
    QgsProperty), or None when it is empty or an expression."""
    if isinstance(value, QgsProcessingOutputLayerDefinition):
        value = value.sink
    if isinstance(value, QgsProperty):
        if value.propertyType() != QgsProperty.StaticProperty:
            return None
        value = value.staticValue()
    return value.strip() if isinstance(value, str) and value.strip() else None


def _enum_words(raw, options):
    """A multiple-choice value (indexes, CLI words, or a comma-separated string of either) as the
    CLI words in the options' order; None when unset or an expression; ValueError for a bad item."""
    words = [v for v, _ in options]
    if not _is_set(raw):
        return None
    if isinstance(raw, str):
        items = raw.split(",")
    elif isinstance(raw, (list, tuple)):
        items = list(raw)
    elif isinstance(raw, int) and not isinstance(raw, bool):
        items = [raw]
    else:
        return None
    chosen = set()
    for item in items:
        if isinstance(item, str):
            text = item.strip().lower()
            if not text:
                continue
            if text in words:
                chosen.add(text)
                continue
            if not text.isdigit():
                raise ValueError(f"'{item.strip()}' is not one of {', '.join(words)}")
            item = int(text)
        if isinstance(item, int) and not isinstance(item, bool) and 0 <= item < len(words):
            chosen.add(words[item])
        else:
            raise ValueError(f"{item!r} is not one of {', '.join(words)} (or 0 to {len(words) - 1})")
    return [w for w in words if w in chosen]


def _forced(summary):
    """Whether a refused run's result was written anyway (``--force``)."""
    verdict = summary.get("verdict") if isinstance(summary, dict) else None
    if not isinstance(verdict, dict):
        return False
    return bool((verdict.get("evidence") or {}).get("forced")) or verdict.get("applied") == "fitted"


#: the kinds of file a run writes (the summary's "outputs"), in the order the log lists them
OUTPUT_KINDS = ("raster", "gcps", "points", "report", "tile_map", "gcp_csv", "vrt")


def _written(declared, paths, default_report):
    """The summary's outputs (kind -> path) in :data:`OUTPUT_KINDS` order, each named by the path this
    algorithm asked for when it is the same file (QGIS loads layers by that name), else by the
    engine's path (a report or tile map the engine placed itself)."""
    asked = {"raster": paths.get("output"), "gcps": paths.get("gcps"), "points": paths.get("points"),
             "report": paths.get("report") or default_report, "tile_map": paths.get("tile_map")}
    kinds = [k for k in OUTPUT_KINDS if k in declared] + sorted(k for k in declared if k not in OUTPUT_KINDS)
    return {k: asked[k] if engine.same_file(asked.get(k), declared[k]) else declared[k] for k in kinds}
