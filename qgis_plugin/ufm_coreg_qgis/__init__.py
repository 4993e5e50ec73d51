"""QGIS plugin "UFM co-registration": a Processing provider over the ufm-coreg engine.

``classFactory`` imports nothing heavy (no engine, no numpy): the engine runs as a separate process.
"""


def classFactory(iface):  # noqa: N802 - QGIS's name
    from .plugin import UfmCoregPlugin

    return UfmCoregPlugin(iface)
