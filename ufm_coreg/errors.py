"""One exception tree for the whole library, translated at the edges.

The CLI maps ``exit_code`` to the process exit status and prints ``str(error)`` as one line; the QGIS
provider raises ``QgsProcessingException(str(error))``. Messages name the problem *and* the fix.
"""
from __future__ import annotations

__all__ = [
    "UfmError",
    "InputError",
    "NoOverlapError",
    "OutputError",
    "ModalityError",
    "WeightsError",
    "ConfigError",
    "CoregistrationError",
    "TooFewGCPsError",
    "RefusedError",
    "CancelledError",
]


class UfmError(Exception):
    """Base of every error ufm-coreg raises on purpose."""

    #: process exit status used by the CLI: 1 co-registration failed, 2 bad usage or input
    exit_code = 2


class InputError(UfmError):
    """An input file is missing, unreadable, not a raster or lacks georeferencing."""


class NoOverlapError(InputError):
    """The two rasters do not overlap (or only in nodata)."""


class OutputError(UfmError):
    """The output cannot be written where asked (exists, same as input, folder not writable)."""


class ModalityError(UfmError):
    """An unknown modality name."""


class WeightsError(UfmError):
    """Model weights missing, corrupt, with a wrong hash or an unsupported format."""


class ConfigError(UfmError, ValueError):
    """An option has an invalid value or an unknown key.

    Also a :class:`ValueError`, so that code written against the standard library's convention for
    a bad argument value catches it too."""


class CoregistrationError(UfmError):
    """Matching ran but did not produce a usable solution."""

    exit_code = 1


class TooFewGCPsError(CoregistrationError):
    """Too few good ground control points survived filtering."""


class RefusedError(CoregistrationError):
    """The quality verdict is ``refused``: applying the warp could do harm."""


class CancelledError(UfmError):
    """The run was cancelled by the user (Ctrl-C, QGIS cancel button)."""

    exit_code = 130
