"""Plots for co-registration results: overlays, matches, residual vectors, tile maps, MMA curves.

matplotlib is an optional extra (``pip install ufm-coreg[plots]``) imported inside the functions.
Figures are made with :class:`matplotlib.figure.Figure` and an Agg canvas, never through pyplot, so
they work without a display and do not pile up in pyplot's global state. Every function returns the
Figure (Jupyter shows it as the cell's value) and, when ``path`` is given, also writes a PNG there.

Images can be numpy arrays (H×W, or H×W×C: the first channel is shown) or raster paths. Paths are
read **decimated** (``out_shape`` reads that use the overviews, or a GDAL warped VRT onto a coarse
display grid), so a plot never loads a whole big scene: at most ``max_size`` pixels along a side.

Pixel convention (DESIGN.md): x = column, y = row, 0-based, the centre of the top-left pixel is
(0, 0). Images are drawn with ``extent`` in those pixel coordinates, so keypoints and GCPs are drawn
where they are, whatever the display decimation. GCP coordinates are work-grid pixels; residuals are
``T(ref_xy) - mov_xy`` in work-grid pixels.
"""
from __future__ import annotations

from ._base import DisplayGrid, read_display
from .curves import plot_mma, plot_training_log
from .images import plot_matches, plot_overlay
from .maps import TILE_STATUS_COLOURS, TILE_STATUS_LABELS, plot_residuals, plot_tile_map
from .summary import summary_figure

__all__ = [
    "DisplayGrid",
    "read_display",
    "plot_overlay",
    "plot_matches",
    "plot_residuals",
    "plot_tile_map",
    "plot_mma",
    "plot_training_log",
    "summary_figure",
    "TILE_STATUS_COLOURS",
    "TILE_STATUS_LABELS",
]
