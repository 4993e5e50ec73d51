"""The Processing provider ``ufm`` (UFM co-registration)."""
from __future__ import annotations

import os

from qgis.core import QgsProcessingProvider
from qgis.PyQt.QtGui import QIcon

from .settings import ENGINE_SETTING, SETTINGS_GROUP

ICON_PATH = os.path.join(os.path.dirname(__file__), "icon.svg")


class UfmProvider(QgsProcessingProvider):
    """Holds ``ufm:coregister`` and the engine-location setting."""

    def id(self):
        return "ufm"

    def name(self):
        return "UFM co-registration"

    def longName(self):
        return "UFM co-registration (ufm-coreg engine)"

    def icon(self):
        return QIcon(ICON_PATH)

    def svgIconPath(self):
        return ICON_PATH

    def load(self):
        try:
            from processing.core.ProcessingConfig import ProcessingConfig, Setting
        except ImportError:  # running without the processing plugin: no settings page
            self.refreshAlgorithms()
            return True
        ProcessingConfig.settingIcons[SETTINGS_GROUP] = self.icon()
        ProcessingConfig.addSetting(Setting(
            SETTINGS_GROUP, ENGINE_SETTING,
            "ufm-coreg executable (or the python / folder of the environment where ufm-coreg is "
            "installed; empty: $UFM_COREG_EXECUTABLE, then ufm-coreg on PATH)",
            "", valuetype=Setting.FILE))
        ProcessingConfig.readSettings()
        self.refreshAlgorithms()
        return True

    def unload(self):
        try:
            from processing.core.ProcessingConfig import ProcessingConfig
        except ImportError:
            return
        if ENGINE_SETTING in ProcessingConfig.settings:
            ProcessingConfig.removeSetting(ENGINE_SETTING)

    def loadAlgorithms(self):
        from .algorithm import CoregisterAlgorithm  # imported when Processing asks, not at startup

        self.addAlgorithm(CoregisterAlgorithm())

    # the engine writes GeoTIFF rasters and GeoPackage/GeoJSON tie points, to files only
    def supportedOutputRasterLayerExtensions(self):
        return ["tif", "tiff"]

    def supportedOutputVectorLayerExtensions(self):
        return ["gpkg", "geojson"]

    def defaultVectorFileExtension(self, hasGeometry=True):
        return "gpkg"

    def defaultRasterFileExtension(self):
        return "tif"

    def supportsNonFileBasedOutput(self):
        return False
