"""The QGIS plugin object: registers the ``ufm`` Processing provider and nothing else."""
from __future__ import annotations

from qgis.core import QgsApplication


class UfmCoregPlugin:
    """Adds the provider in ``initProcessing`` (also called by QGIS for headless Processing) and
    removes it in ``unload``."""

    def __init__(self, iface=None):
        self.iface = iface
        self.provider = None

    def initProcessing(self):
        if self.provider is None:
            from .provider import UfmProvider

            self.provider = UfmProvider()
            QgsApplication.processingRegistry().addProvider(self.provider)

    def initGui(self):
        self.initProcessing()

    def unload(self):
        if self.provider is not None:
            QgsApplication.processingRegistry().removeProvider(self.provider)
            self.provider = None
