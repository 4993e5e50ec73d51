"""The dialog's words for ``ufm:coregister``: the help panel, each parameter's tooltip, the
engine's advice rewritten with the dialog's parameter names (``--moving-band`` -> "Moving band"),
and the plugin's wording of the verdict's reason and warning codes (:data:`VERDICT_TEXTS`).

Plain text only (no QGIS import), so that it can be read and tested anywhere.
"""
from __future__ import annotations

import re
import string

#: the engine's options that this algorithm has a parameter for -> the parameter's name in the dialog
OPTION_LABELS = {
    "--moving-band": "Moving band", "--reference-band": "Reference band",
    "--moving-modality": "Moving modality", "--reference-modality": "Reference modality",
    "--transform": "Transform", "--resampling": "Resampling", "--matcher": "Matcher",
    "--tile-size": "Tile size", "--max-tiles": "Maximum number of tiles", "--device": "Device",
    "--moving-qa": "Moving quality band", "--reference-qa": "Reference quality band",
    "--moving-qa-type": "Moving quality band type", "--reference-qa-type": "Reference quality band type",
    "--cloud-screen": "Built-in cloud screen", "--strict": "Strict",
    "--max-shift": "Maximum shift searched", "--work-resolution": "Work resolution",
    "--coarse-search": "Coarse search", "--rotation-search": "Rotation search",
    "--matcher-option": "Matcher options",
    "--moving-mask": "Moving mask raster", "--reference-mask": "Reference mask raster",
    "--qa-classes": "Quality band classes to mask", "--min-quality": "Lowest verdict whose result is written",
    "--min-correction": "Smallest correction applied", "--force": "Force",
    "--tile-map": "Per-tile map", "--report": "Report", "--points": "QGIS georeferencer GCP file",
    "--gcps": "Tie points",
}
_OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*[a-z0-9]")


def dialog_words(text):
    """The engine's advice with its command-line options named as this dialog's parameters
    (``--moving-band`` -> ``"Moving band"``); options the dialog has no parameter for stay."""
    return _OPTION.sub(lambda m: f'"{OPTION_LABELS[m.group(0)]}"' if m.group(0) in OPTION_LABELS
                       else m.group(0), str(text))


#: per-parameter help (the dialog's tooltips); the quality options of the engine (docs/trust.md)
PARAM_HELP = {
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
    "MATCHER": "ufm: the learned multi-modal matcher; classical: sub-pixel phase correlation "
               "(same-sensor images and optical bands); structural: oriented-gradient templates "
               "(SAR, thermal and other cross-sensor pairs); sift, orb, akaze: OpenCV keypoint matchers; auto: chosen from "
               "the modalities (--matcher).",
    "MAX_SHIFT": "The largest displacement searched, in work pixels; give it when the rasters are "
                 "known to be far apart, or to keep the search small. Empty: the engine's default "
                 "(--max-shift).",
    "COARSE_SEARCH": "Before the tiles are matched, both rasters are read onto a coarse grid and one "
                     "displacement is searched for the whole overlap (± 20 % of it, 64-256 work "
                     "pixels; Maximum shift sets it); when it is trusted and 16 pixels or more, every "
                     "tile is read displaced by it, so rasters whose georeferencing is far off still "
                     "align. Off: the tiles search on their own (--coarse-search off).",
    "ROTATION_SEARCH": "For a moving raster whose georeferencing may be rotated (a scan placed by hand, "
                       "swapped axes): before the tiles are matched, the moving raster is also matched "
                       "rotated by 90°, 180° and 270° on a coarse grid, and its tiles are read through "
                       "the rotation that matches best. Off by default; it costs a few seconds per "
                       "scene (the report's rotation_search says what it found and how long it took; "
                       "--rotation-search).",
    "MATCHER_OPTIONS": "Options of the matcher, KEY=VALUE separated by spaces (or by a comma before "
                       "the next KEY=), e.g. for UFM max_side=none (its network at full tile size; the "
                       "default is 384 px), threshold=0.2 (the match confidence) or preset=pair (the "
                       "pair-level cascade in every tile). A value may hold commas; each option is "
                       "passed on its own. Empty: the engine's defaults; an option the matcher "
                       "does not take is an error naming the ones it does (--matcher-option).",
    "WORK_RESOLUTION": "The pixel size of the grid the matching runs on, in the reference CRS's "
                       "units. Empty: the coarser of the two rasters. A coarser grid is faster and "
                       "tolerates larger shifts (--work-resolution).",
    "MOVING_MASK": "A raster in any CRS whose 0 pixels are left out of the matching of the moving "
                   "image (clouds, water, changed areas); nonzero pixels are used (--moving-mask).",
    "REFERENCE_MASK": "As the moving mask, for the reference image: 0 = masked, nonzero = valid "
                      "(--reference-mask).",
    "QA_CLASSES": "Which classes of the quality bands are masked: cloud, cloud shadow, cirrus, snow, "
                  "water. Empty: cloud, cloud shadow, cirrus and snow. Needs a quality band "
                  "(--qa-classes).",
    "MIN_QUALITY": "The lowest verdict whose result is written: aligned-with-warnings (the engine's "
                   "default) or aligned (any warning refuses, as Strict). Empty: the engine's default "
                   "(--min-quality).",
    "MIN_CORRECTION": "Corrections whose RMS is below this many work pixels are not applied: the "
                      "rasters are reported 'already aligned' and the pixels are kept. A correction "
                      "must also exceed 3 of its measured standard errors. Empty: 0.35 for optical "
                      "bands, 0.5 across modalities; 0: no minimum, the measured uncertainty alone "
                      "decides (--min-correction).",
    "FORCE": "Write the aligned raster, tie points and .points file even when the verdict is "
             "refused, for inspection. The run still fails (as the command line exits with status "
             "1), and the log says where the files are (--force).",
    "TILE_MAP": "A GeoJSON polygon layer (WGS 84), one polygon per tile, with its status, its "
                "matches and the tie points kept from it; written also when the run is refused. "
                "Skipped: the engine writes it next to the report when the verdict is not a plain "
                "'aligned' (--tile-map).",
}

SHORT_HELP = """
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
(1-based) used for matching; empty: chosen from the band descriptions (VV of a Sentinel-1 stack, the
red band B4 of a Sentinel-2 or Landsat 8/9 stack, otherwise band 1). All bands are written to the output.</dd>
<dt>Reference raster / Reference band</dt><dd>the raster whose georeferencing is trusted; the output
is written on its grid and in its CRS.</dd>
<dt>Modality</dt><dd>what each image shows (optical, sar, nir, swir, thermal, infrared, depth, map,
night); <i>auto</i> guesses from the data and file name. Setting it helps the learned matcher.</dd>
<dt>Transform</dt><dd><i>shift</i> (translation), <i>affine</i>, <i>polynomial 2/3</i> or
<i>thin-plate spline</i> (local distortions, needs many tie points). <i>auto</i> picks the
simplest one that cross-validation supports.</dd>
<dt>Resampling</dt><dd>how output pixel values are computed by GDAL's warper: nearest (class maps), bilinear,
cubic (default), lanczos, cubicspline, or a block statistic when the output pixel is coarser (average,
mode for class maps, max, min, med, q1, q3, sum, rms), as gdalwarp's -r names them.</dd>
<dt>Matcher (advanced)</dt><dd><i>ufm</i> is the learned multi-modal matcher, <i>classical</i> a
fast phase-correlation matcher for same-sensor images and optical bands, <i>structural</i> an
oriented-gradient template matcher for SAR &harr; optical and other cross-sensor pairs, <i>sift</i>,
<i>orb</i> and <i>akaze</i>
OpenCV keypoint matchers, <i>auto</i> chooses from the modalities.</dd>
<dt>Tile size / Maximum tiles (advanced)</dt><dd>the overlap is matched tile by tile; larger tiles
tolerate larger misregistration, more tiles give more tie points but take longer. 0 keeps the
engine's defaults.</dd>
<dt>Maximum shift / Work resolution (advanced)</dt><dd>the largest displacement searched (work
pixels) and the pixel size of the matching grid (reference CRS units); empty keeps the engine's
defaults.</dd>
<dt>Device (advanced)</dt><dd>cpu, cuda (NVIDIA GPU) or auto.</dd>
<dt>Matcher options (advanced)</dt><dd>KEY=VALUE options of the matcher, separated by spaces
(e.g. <code>max_side=none preset=pair</code> for UFM); a value may hold commas
(a comma separates options only before the next <code>KEY=</code>); empty keeps the engine's defaults.</dd>
<dt>Mask rasters (advanced)</dt><dd>a raster per image, in any CRS: 0 = left out of the matching,
nonzero = used.</dd>
<dt>Quality bands (advanced)</dt><dd>the QA band of each product (Landsat BQA or QA_PIXEL,
Sentinel-2 SCL or QA60) and its layout (<i>auto</i>: from the file name); clouds, cloud shadows,
cirrus and snow (or the classes chosen in <i>Quality band classes to mask</i>) are then left out of
the matching.</dd>
<dt>Built-in cloud screen (advanced)</dt><dd>for optical data without a QA band: masks bright,
cloud-like pixels (and water on NIR/SWIR bands). It cannot tell snow, sand or roofs from clouds.</dd>
<dt>Lowest verdict written / Strict (advanced)</dt><dd><i>aligned</i> (or Strict) refuses the
result on any quality warning; only a plain <i>aligned</i> verdict writes a raster.</dd>
<dt>Smallest correction applied (advanced)</dt><dd>corrections below it (work pixels) are not
applied: "already aligned" (a correction must also exceed its measured uncertainty). Empty: 0.35
(optical bands) or 0.5 (across modalities); 0: no minimum.</dd>
<dt>Force (advanced)</dt><dd>write the result even when the verdict is refused, to inspect it; the
run still fails and the log names the files.</dd>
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
<dt>Per-tile map (optional)</dt><dd>a GeoJSON polygon layer of where matching worked, one polygon
per tile; also written when the run is refused.</dd>
</dl>
<p>The verdict, transform, number of GCPs and residual RMSE are printed in the log and returned as
outputs (VERDICT, VERDICT_REASONS, VERDICT_WARNINGS, VERDICT_REASON_CODES, VERDICT_WARNING_CODES,
ALREADY_ALIGNED, APPLIED, TRANSFORM, N_GCPS, RMSE_PX, SHIFT_X_PX, SHIFT_Y_PX, and TILE_MAP when a tile
map was written). In scripts the choice
parameters also accept the command-line words, e.g.
<code>{'MATCHER': 'classical', 'TRANSFORM': 'shift'}</code>.</p>
"""


#: the plugin's own wording of the engine's main verdict codes (``reason_codes`` / ``warning_codes``
#: of the summary's verdict; the catalogue, with the data each code carries, is the engine's
#: ``ufm_coreg.geo.reasons.CODES``). Each code has one or more templates, tried in order: the first
#: whose ``{fields}`` the code's data all give, and can be formatted with, is used. A code that is not
#: here (``other`` included, and codes whose message quotes other messages, such as
#: ``warnings_not_accepted`` and ``already_aligned``), or whose data fit no template, is shown in the
#: engine's own words (:func:`verdict_text` returns None).
VERDICT_TEXTS = {
    # refusals
    "no_matches": (
        "no match in any of the {n_tiles} tiles: the images may not share content (wrong files, clouds, "
        "very different sensors); try another \"Matcher\" or set the modalities",
    ),
    "too_few_gcps": (
        "only {n_gcps} good tie points survived filtering, fewer than the {min_gcps} required: try more "
        "tiles (\"Maximum number of tiles\") or another \"Matcher\"",
    ),
    "few_independent_gcps": (
        "only {n} independent tie points (after merging {merged} duplicates), fewer than the {minimum} "
        "required",
        "only {n} independent tie points, fewer than the {minimum} required",
    ),
    "low_inlier_ratio": (
        "only {ratio:.1%} of the {n_raw} matches survived the outlier filters (at least {minimum:.0%} "
        "needed): most matches are wrong",
    ),
    "cross_validation_failed": (
        "the {kind} transform could not be cross-validated on {n} tie points",
    ),
    "held_out_misfit": (
        "tie points left out of the fit miss the {kind} transform by {rmse_px:.2f} px RMS (at most "
        "{maximum_px:g} px): they do not agree on one correction",
    ),
    "small_coverage": (
        "the tie points span {hull_fraction:.1%} of the overlap, too little to fit the {kind} transform "
        "(at least {minimum:.0%})",
    ),
    "mirrored_model": (
        "the fitted {kind} transform mirrors the image: the tie points follow a flipped or unrelated image",
    ),
    "implausible_rotation": (
        "the fitted {kind} transform rotates the image by up to {rotation_deg:.1f}° (at most "
        "{maximum_deg:g}°): implausible between georeferenced rasters",
    ),
    "implausible_scale": (
        "the fitted {kind} transform scales the image by {min_scale:.2f}-{max_scale:.2f} (at most "
        "{maximum_change:.0%} change): implausible between georeferenced rasters",
    ),
    "similarity_lowered": (
        "the warp lowers the similarity of the images ({kind} {before:.3f} -> {after:.3f}): it would "
        "misalign them",
    ),
    # warnings
    "tiles_failed": (
        "{n_failed} of {n_tiles} tiles failed in the matcher",
    ),
    "high_residual_rmse": (
        "the residual RMSE is {rmse_px:.2f} px: the fit may be poor; check the tie points (\"Tie points\" "
        "output)",
    ),
    "limited_independent_gcps": (
        "only {n} independent tie points ({recommended} or more recommended): the fit rests on little "
        "evidence",
        "only {n} independent tie points: the fit rests on little evidence",
    ),
    "weak_inlier_ratio": (
        "only {ratio:.1%} of the {n_raw} matches survived the outlier filters",
    ),
    "held_out_miss": (
        "tie points left out of the fit miss it by {rmse_px:.2f} px RMS",
    ),
    "partial_coverage": (
        "the tie points span only {hull_fraction:.0%} of the overlap: the correction elsewhere is "
        "extrapolated",
    ),
    "empty_quadrants": (
        "no tie point in the {quadrants} quadrant(s) of the overlap",
    ),
    "tile_disagreement": (
        "tile {tile} disagrees with the fit by {median_residual_px:.2f} px (median residual)",
    ),
    "extrapolated_model": (
        "the {kind} transform is extrapolated over {unsupported_fraction:.0%} of the overlap (no tie "
        "point within {support_px:.0f} px), where it reaches {extrapolated_max_px:.2f} px against "
        "{correction_max_px:.2f} px near the tie points",
    ),
    "low_similarity": (
        "the images are barely similar after the warp ({kind} {after:.3f})",
    ),
}


def _field_names(template):
    return {name.split(".")[0].split("[")[0] for _, name, _, _ in string.Formatter().parse(template) if name}


def verdict_text(item, translate=None):
    """One verdict reason or warning in the plugin's words: ``item`` is its code object
    (``{"code": ..., **data}``); ``translate`` (the algorithm's ``tr``) translates the template before
    the data fill it. None when the code has no wording here or its data fit no template: show the
    engine's message then."""
    if not isinstance(item, dict):
        return None
    templates = VERDICT_TEXTS.get(str(item.get("code")))
    if not templates:
        return None
    data = {k: (", ".join(str(x) for x in v) if isinstance(v, (list, tuple)) else v)
            for k, v in item.items() if k != "code"}
    for template in templates:
        if not _field_names(template) <= set(data):
            continue
        try:
            return (translate or str)(template).format(**data)
        except (ValueError, TypeError, KeyError, IndexError):
            continue
    return None
