"""Verdict reasons, warnings and suggestions as codes with data.

A :class:`Reason` is the engine's one-line message (it *is* that string, so reports, logs and the CLI
print it as they print any text) carrying a stable ``code`` and the numbers behind it (``data``).
Control flow and tests test codes, never wording; front ends (the QGIS plugin) may render their own
wording from the code and data and fall back to the message for a code they do not know.
``report["verdict"]`` lists the messages under ``reasons`` / ``warnings`` / ``suggestions`` and the codes
with their data under ``reason_codes`` / ``warning_codes`` / ``suggestion_codes`` (same order, one object
``{"code": ..., **data}`` each). The catalogue of codes is :data:`CODES`; docs/trust.md ("Codes for
scripts") gives each code's data fields.
"""
from __future__ import annotations

from typing import Any

__all__ = ["Reason", "CODES", "codes_of", "data_fields"]

#: every code a verdict reason or warning can carry, with what it means
CODES: dict[str, str] = {
    "other": "a message without a code of its own",
    # refusals and warnings of the engine's own stages (ufm_coreg.engine)
    "no_matches": "the matcher found no match in any tile (n_tiles)",
    "too_few_gcps": "fewer good GCPs survived filtering than min_gcps (n_gcps, min_gcps)",
    "too_few_gcps_for_transform": "too few GCPs for the transform kind asked for (transform)",
    "tiles_failed": "the matcher failed on some tiles (n_failed, n_tiles)",
    "high_residual_rmse": "the fit's residual RMSE is above 1 px (rmse_px)",
    "fallback_shift": "too few GCPs for the fit: --fallback shift fitted a shift (n_gcps)",
    "forced": "--force: the output is written although the verdict is refused",
    # refusals of the quality verdict (ufm_coreg.geo.quality.assess)
    "few_independent_gcps": "fewer independent GCPs than min_independent_gcps (n, merged, minimum)",
    "low_inlier_ratio": "too few matches survived the outlier filters (ratio, n_raw, minimum)",
    "cross_validation_failed": "the model could not be fitted on the held-out folds (kind, n)",
    "held_out_misfit": "held-out GCPs miss the fit by more than max_cv_rmse_px (kind, rmse_px, maximum_px)",
    "small_coverage": ("the GCPs' convex hull is too small a share of the overlap for the model"
                       " (kind, hull_fraction, minimum)"),
    "mirrored_model": "the fitted model mirrors the image (kind)",
    "implausible_rotation": ("the fitted model rotates the image by more than max_rotation_deg"
                             " (kind, rotation_deg, maximum_deg)"),
    "implausible_scale": ("the fitted model scales the image by more than max_scale_change"
                          " (kind, min_scale, max_scale, maximum_change)"),
    "similarity_lowered": "the warp makes the images less similar (kind, before, after, mean_correction_px)",
    "content_contradicts_warp": ("enough image windows are aligned elsewhere than the warp"
                                 " (n_contradicted, n_windows, share, maximum_share,"
                                 " window, offset_px, at_warp, best)"),
    "warnings_not_accepted": "--strict: the verdict had warnings, listed by their codes (warnings)",
    # the reason of an "already aligned" verdict, and its parts (under "because")
    "already_aligned": "the correction is not applied, the identity is (decided_by, because)",
    "correction_not_significant": "the F test against the identity does not reject it (p_value, alpha)",
    "correction_not_measured": ("the correction is within significance_z standard errors of zero"
                                " (correction_rms_px, correction_mean_px, n_check,"
                                " se_rms_px, z_rms, se_mean_px, z_mean, significance_z)"),
    "correction_below_minimum": "the correction is below min_correction_px (correction_rms_px, minimum_px)",
    # warnings of the quality verdict
    "limited_independent_gcps": "fewer independent GCPs than warn_independent_gcps (n, recommended)",
    "weak_inlier_ratio": ("fewer matches survived the outlier filters than warn_inlier_ratio"
                          " (ratio, n_raw, recommended)"),
    "held_out_miss": "held-out GCPs miss the fit by more than warn_cv_rmse_px (rmse_px, limit_px)",
    "partial_coverage": ("the GCPs' convex hull is below warn_hull_fraction of the overlap"
                         " (hull_fraction, recommended)"),
    "empty_quadrants": "quadrants of the overlap without a GCP (quadrants)",
    "tile_disagreement": ("a tile's median residual exceeds max_tile_disagreement_px"
                          " (tile, median_residual_px, limit_px)"),
    "extrapolated_model": ("the model reaches far more where no GCP supports it"
                           " (kind, unsupported_fraction, support_px, extrapolated_max_px, correction_max_px)"),
    "low_similarity": "the images are barely similar after the warp (kind, after, minimum)",
    "some_windows_contradict_warp": ("image windows aligned elsewhere than the warp, too few to refuse"
                                     " (n_contradicted, n_windows, share, window, offset_px, at_warp, best)"),
    # suggestions: the next step of a refused or weak run (ufm_coreg.geo.quality.suggest)
    "accept_warnings": "--strict refused warnings: review them, accept them with --min-quality or --force",
    "widen_coverage": "the GCPs cover little: mask less, use more tiles or a simpler model (hull_fraction)",
    "try_another_band": "matching failed in most tiles: try other bands (n_failed, n_tiles)",
    "coarse_search_moved": "the coarse search moved the tiles: --coarse-search off if that is too far (offset)",
    "coarse_search_unsure": "the coarse search trusted no displacement: a larger --max-shift (search_px)",
    "try_rotation_search": "the moving raster may be rotated: --rotation-search",
    "raise_max_shift": "a tile's search reached its limit: a larger --max-shift (found_px, max_shift_px)",
    "give_max_shift": "large shifts were found: give --max-shift and check the georeferencing (found_px)",
    "set_modalities": "the modalities were guessed: set them (modalities)",
    "coarser_work_resolution": "a cross-modal pair: a coarser --work-resolution (work_resolution)",
    "mask_clouds": "clouds or water may hold wrong GCPs: mask them",
    "check_overlap": "no specific advice: check that the rasters show the same area and overlap",
}


class Reason(str):
    """A message with a ``code`` (a key of :data:`CODES`) and ``data`` (JSON-serialisable numbers)."""

    code: str
    data: dict

    def __new__(cls, code: str, message: str, **data: Any) -> "Reason":
        if code not in CODES:
            raise KeyError(f"unknown verdict reason code {code!r}; add it to ufm_coreg.geo.reasons.CODES")
        obj = super().__new__(cls, message)
        obj.code, obj.data = code, dict(data)
        return obj

    def __reduce__(self):  # pickling (process pools) keeps code and data
        return (_rebuild, (self.code, str(self), self.data))

    def to_dict(self) -> dict:
        return {"code": self.code, **self.data}


def _rebuild(code: str, message: str, data: dict) -> Reason:
    return Reason(code, message, **data)


def codes_of(messages) -> list[dict]:
    """``[{"code": ..., **data}]`` for a list of messages; a plain string gets the code ``other``."""
    return [m.to_dict() if isinstance(m, Reason) else {"code": "other"} for m in messages]


def data_fields(code: str) -> tuple[str, ...]:
    """The data fields a code carries: the names its :data:`CODES` entry lists in its closing
    parentheses (none when it ends without them)."""
    text = CODES[code].rstrip()
    if not text.endswith(")"):
        return ()
    return tuple(n.strip() for n in text[text.rindex("(") + 1:-1].split(","))
