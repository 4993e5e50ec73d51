"""Style the tie-point layer when Processing loads it: points graded by their residual."""
from __future__ import annotations

from qgis.core import (
    QgsClassificationQuantile,
    QgsGraduatedSymbolRenderer,
    QgsMarkerSymbol,
    QgsProcessingLayerPostProcessorInterface,
    QgsStyle,
    QgsVectorLayer,
)

RESIDUAL_FIELD = "residual_px"


def style_gcp_layer(layer, classes: int = 5) -> bool:
    """Graduated green-to-red markers by ``residual_px`` (quantiles); False if there is no such field."""
    if not isinstance(layer, QgsVectorLayer) or layer.fields().indexOf(RESIDUAL_FIELD) < 0:
        return False
    symbol = QgsMarkerSymbol.createSimple({"name": "circle", "size": "2.4", "outline_color": "35,35,35"})
    renderer = QgsGraduatedSymbolRenderer(RESIDUAL_FIELD)
    renderer.setSourceSymbol(symbol)
    ramp = QgsStyle.defaultStyle().colorRamp("RdYlGn")
    if ramp is not None:
        ramp.invert()  # small residuals green, large red
        renderer.setSourceColorRamp(ramp)
    renderer.setClassificationMethod(QgsClassificationQuantile())
    renderer.updateClasses(layer, max(1, min(classes, layer.featureCount() or 1)))
    if ramp is not None:
        renderer.updateColorRamp(ramp)
    layer.setRenderer(renderer)
    layer.triggerRepaint()
    return True


class GcpLayerStyler(QgsProcessingLayerPostProcessorInterface):
    """Applies :func:`style_gcp_layer` to the GCPS output once QGIS has loaded it."""

    #: Processing keeps only a C++ pointer: hold the Python object until it has run
    instance = None

    def postProcessLayer(self, layer, context, feedback):  # noqa: N802 - QGIS's name
        if style_gcp_layer(layer):
            feedback.pushDebugInfo(f"styled {layer.name()} by {RESIDUAL_FIELD}")

    @staticmethod
    def create() -> "GcpLayerStyler":
        GcpLayerStyler.instance = GcpLayerStyler()
        return GcpLayerStyler.instance
