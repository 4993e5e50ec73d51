"""The provider setting that names the engine (Settings > Options > Processing > Providers)."""
from __future__ import annotations

#: ProcessingConfig setting name (stored in QgsSettings as Processing/Configuration/<name>)
ENGINE_SETTING = "UFM_COREG_EXECUTABLE"
#: group shown in the Processing options dialog (the provider's long name)
SETTINGS_GROUP = "UFM co-registration"


def configured_engine() -> str | None:
    """The engine path configured in QGIS ('' or None when unset)."""
    try:
        from processing.core.ProcessingConfig import ProcessingConfig

        value = ProcessingConfig.getSetting(ENGINE_SETTING)
        if value is not None:
            return str(value)
    except ImportError:  # processing plugin not loaded: read the stored value directly
        pass
    from qgis.core import QgsSettings

    value = QgsSettings().value("Processing/Configuration/" + ENGINE_SETTING, "")
    return str(value) if value else None
