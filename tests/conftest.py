"""Shared fixtures (the shared data folder, skipped with a reason when absent) and the strict switch.

``UFM_COREG_STRICT=1`` (set by ``.ci/run``) turns every skip into a failure that names its reason: a
missing ``../shared/data``, a missing optional dependency (``pytest.importorskip``), missing weights,
a module that skips itself at collection. Without the switch such tests skip with their reason, as
they should on a developer's machine without the data. ``tests/qgis`` is not collected by a Python
without QGIS (the project venv): ``tests/test_qgis_suite.py`` runs it under QGIS's own Python and,
under the switch, fails when QGIS is missing or when anything inside that run skipped.
"""
from __future__ import annotations

import importlib.util
import os
import sys

import pytest

from ufm_coreg.datasets import data_root

STRICT_ENV = "UFM_COREG_STRICT"

if os.environ.get("PYTEST_XDIST_WORKER"):
    # the test processes share the machine's cores: one torch thread each (the Matcher and the
    # engine's CLI subprocesses read it)
    os.environ.setdefault("OMP_NUM_THREADS", "1")



def _have_qgis() -> bool:
    # "qgis.core", not "qgis": with tests/ on sys.path, tests/qgis is itself a namespace package "qgis"
    try:
        return importlib.util.find_spec("qgis.core") is not None
    except ImportError:
        return False
    finally:
        parent = sys.modules.get("qgis")
        if parent is not None and getattr(parent, "__file__", None) is None:
            del sys.modules["qgis"]  # the namespace package that finding it imported, not QGIS


#: tests/qgis needs QGIS's Python; under any other Python its modules would only skip themselves
collect_ignore = [] if _have_qgis() else ["qgis"]


def strict() -> bool:
    """Whether skips are failures (``UFM_COREG_STRICT`` set to anything but empty, 0, false or no)."""
    return os.environ.get(STRICT_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _reason(longrepr) -> str:
    if isinstance(longrepr, tuple) and len(longrepr) == 3:  # (path, line, "Skipped: reason")
        return str(longrepr[2])
    return str(longrepr)


def _fail_skip(report, what: str) -> None:
    report.outcome = "failed"
    report.longrepr = (f"{what} skipped under {STRICT_ENV}=1, where every test must run: "
                       f"{_reason(report.longrepr)}")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and strict() and not hasattr(report, "wasxfail"):
        _fail_skip(report, item.nodeid)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and strict():
        _fail_skip(report, collector.nodeid)


#: tests measured above 2.5 s (wall time, on this machine kind with other jobs running: generous) by a
#: run of the suite's unmarked tests; ``pytest -m "not slow"`` (the fast lane) leaves
#: them out, the full suite (what CI runs) has them. A whole file (every test in it), a test function
#: (every parametrisation) or one parametrisation, by node id. Tests can also carry
#: ``@pytest.mark.slow`` themselves; under UFM_COREG_STRICT a name here that a collected file no longer
#: has is an error, so the list cannot go stale silently.
SLOW_FILES = frozenset({
    'tests/bench/test_bench_tile_max_side.py',
    'tests/engine/test_engine_accuracy_real.py',
    'tests/scale/test_streaming.py',
    'tests/trust/test_real_pairs.py',
    'tests/trust/test_trust_engine.py',
})
SLOW_TESTS = frozenset({
    'tests/model/test_network.py::test_fine_outputs_are_differentiable',
    'tests/model/test_network.py::test_forward_shapes',
    'tests/model/test_network.py::test_routing_cross_modal_pair',
    'tests/model/test_structure_input.py::test_structure_model_round_trip_and_refusal',
    'tests/model/test_matcher.py::test_max_matches_keeps_the_most_confident',
    'tests/geo/test_pair_search.py::test_region_holdout_rejects_a_model_that_only_interpolates_neighbours',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VV vs clouded S2 chip-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[smooth noise vs smooth noise-sift]',
    'tests/bench/test_bench_scenes.py::test_before_error_is_the_known_shift',
    'tests/bench/test_bench_scenes.py::test_real_cases_score_what_the_engine_wrote',
    'tests/cli/test_cli_coregister.py::test_apply_command',
    'tests/cli/test_cli_coregister.py::test_coarse_search_option',
    'tests/cli/test_cli_errors.py::test_matcher_option_reaches_the_matcher',
    'tests/cli/test_cli_errors.py::test_sigterm_mid_run_exits_130_and_leaves_nothing',
    'tests/cli/test_cli_first_contact.py::test_a_forced_output_is_marked_in_its_report_and_its_tags',
    'tests/cli/test_cli_first_contact.py::test_a_refused_overwrite_run_leaves_no_stale_aligned_result',
    'tests/cli/test_cli_first_contact.py::test_every_file_has_the_raster_s_mode',
    'tests/cli/test_cli_first_contact.py::test_gdalwarp_overwrite_spelling_replaces_the_output_and_writes_no_verwrite',
    'tests/cli/test_cli_first_contact.py::test_the_summary_says_which_file_moved_and_which_way',
    'tests/cli/test_demo_real.py::test_demo_aligns_the_real_sample',
    'tests/engine/test_band_choice.py::test_cli_says_which_band',
    'tests/engine/test_band_choice.py::test_engine_matches_the_described_bands',
    'tests/engine/test_band_choice.py::test_sen1floods11_stacks_align',
    'tests/engine/test_coarse_search.py::test_a_process_pool_reads_the_displaced_tiles_too',
    'tests/engine/test_coarse_search.py::test_coarse_offset_finds_a_large_shift_and_rounds_it',
    'tests/engine/test_coarse_search.py::test_coarse_offset_leaves_a_small_shift_to_the_tiles',
    'tests/engine/test_coarse_search.py::test_sar_to_optical_georeferenced_100_px_off_is_aligned',
    'tests/engine/test_coarse_search.py::test_the_engine_aligns_a_pair_beyond_the_tile_search',
    'tests/engine/test_engine_pipeline.py::test_demo_pair_is_aligned_to_a_small_fraction_of_a_pixel',
    'tests/engine/test_engine_pipeline.py::test_exports_carry_moving_native_pixels_and_true_map_positions',
    'tests/engine/test_engine_pipeline.py::test_given_modalities_and_band_choice_are_reported',
    'tests/engine/test_engine_pipeline.py::test_local_pool_executor_gives_the_in_process_result',
    'tests/engine/test_engine_pipeline.py::test_moving_in_geographic_coordinates',
    'tests/engine/test_engine_pipeline.py::test_nan_inf_areas_are_ignored_and_all_nodata_overlap_is_an_error',
    'tests/engine/test_engine_pipeline.py::test_no_resample_keeps_pixels_and_corrects_the_geotransform',
    'tests/engine/test_engine_pipeline.py::test_other_crs_and_pixel_size',
    'tests/engine/test_engine_pipeline.py::test_progress_is_monotonic_and_cancellation_leaves_nothing',
    'tests/engine/test_engine_pipeline.py::test_too_few_gcps_fails_without_output_unless_fallback',
    'tests/engine/test_engine_pipeline.py::test_ufm_in_the_engine_uses_the_scene_lattice',
    'tests/engine/test_engine_pipeline.py::test_unrelated_images_fail_with_too_few_gcps',
    'tests/engine/test_gdal_warp.py::test_written_raster_equals_gdalwarp_on_the_exported_vrt',
    'tests/engine/test_rotation_search.py::test_cli_coregister_and_batch',
    'tests/engine/test_rotation_search.py::test_rotated_pair_is_refused_without_the_search',
    'tests/engine/test_rotation_search.py::test_rotation_search_finds_the_rotation_and_aligns',
    'tests/engine/test_rotation_search.py::test_the_refusal_advises_the_rotation_search',
    'tests/engine/test_rotation_search.py::test_zero_wins_on_an_aligned_pair',
    'tests/eval/test_eval_runner.py::test_cli_evaluate_same_grid',
    'tests/geo/test_classical.py::test_auto_transform_picks_the_warp_kind',
    'tests/geo/test_classical.py::test_band_to_band_known_warps[landsat8 red -> NIR-ref_spec0-mov_spec0-mods0]',
    'tests/geo/test_guided.py::test_guided_rematch_keeps_the_input_when_the_templates_do_not_confirm_the_model',
    'tests/geo/test_guided.py::test_guided_rematch_on_a_large_image_is_dense_and_sub_pixel',
    'tests/geo/test_pair_search.py::test_auto_choice_drops_an_unconfirmed_tps',
    'tests/geo/test_structural.py::test_engine_default_and_structural_align_s1_to_s2_within_a_pixel',
    'tests/geo/test_structural.py::test_real_s1_to_s2_subpixel_shift',
    'tests/geo/test_structural.py::test_unrelated_tiles_give_few_confident_matches',
    'tests/geo/test_transforms.py::test_auto_chooses_affine_for_a_pure_affine_warp',
    'tests/geo/test_transforms.py::test_select_transform_prefers_simple_models',
    'tests/geo/test_transforms.py::test_tps_smoothing_auto_is_chosen_and_explicit_works',
    'tests/model/test_matcher.py::test_guided_rematching_replaces_rough_matches_by_denser_sub_pixel_ones',
    'tests/model/test_matcher.py::test_hypothesis_gate_skips_the_hypotheses_on_a_strongly_supported_first_set',
    'tests/model/test_matcher.py::test_inference_under_deterministic_algorithms',
    'tests/model/test_matcher.py::test_real_tiny_model_end_to_end_deterministic',
    'tests/model/test_matcher.py::test_recheck_searches_when_the_images_do_not_confirm_a_same_modality_pair',
    'tests/model/test_matcher.py::test_scale_hypothesis_rescues_a_network_wrong_at_full_scale_on_sar_pairs_only',
    'tests/model/test_matcher.py::test_structural_hypothesis_rescues_a_wrong_network_on_sar_pairs_only',
    'tests/model/test_network.py::test_add_modality_keeps_existing_outputs',
    'tests/model/test_network.py::test_empty_fine_and_masks',
    'tests/scale/test_batch.py::test_a_time_series_is_aligned_onto_its_first_image',
    'tests/scale/test_batch.py::test_batch_on_the_same_dask_cluster_equals_in_process',
    'tests/scale/test_batch.py::test_cancelling_keeps_the_finished_rasters_and_a_true_summary',
    'tests/scale/test_batch.py::test_cli_batch_time_series_on_a_running_dask_scheduler',
    'tests/scale/test_batch.py::test_many_rasters_onto_one_reference_with_a_failure',
    'tests/scale/test_dask_executor.py::test_a_bare_client_is_accepted_as_executor_and_matchers_are_built_once_per_worker',
    'tests/scale/test_dask_executor.py::test_an_own_local_cluster_is_started_and_closed',
    'tests/scale/test_dask_executor.py::test_dask_cluster_gives_the_same_gcps_and_transform_as_in_process',
    'tests/test_viz.py::test_overlay_before_after_all_modes',
    'tests/test_viz.py::test_summary_figure_from_report',
    'tests/train/test_config_cli.py::test_packaged_recipes_never_use_validation_data',
    'tests/train/test_resume.py::test_kill_and_resume_same_curve',
    'tests/train/test_resume.py::test_lr_schedule_and_auto_horizon',
    'tests/train/test_scene_split.py::test_recipes_read_no_validation_scene',
    'tests/train/test_sources.py::test_srif_split_and_kinds',
    'tests/trust/test_masks.py::test_masks_reach_workers_that_cannot_read_the_mask_rasters',
    'tests/trust/test_quality.py::test_block_cross_validation_exposes_a_local_cluster_that_a_spline_follows',
    'tests/trust/test_quality.py::test_null_corrections_stay_within_three_standard_errors',
    'tests/trust/test_refusals.py::test_a_refused_run_keeps_an_explicit_report_and_its_tile_map',
    'tests/trust/test_refusals.py::test_the_coarse_search_trusts_no_displacement_between_unmatchable_images',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[AROSICS S2 vs L8-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[AROSICS S2: 2 km apart-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 red vs S2 NIR-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 red vs S2 NIR-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 red vs S2 NIR-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 red vs S2 NIR-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 red: north-west vs south-east-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 red: north-west vs south-east-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 under a full cloud deck vs L8-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 under a full cloud deck vs L8-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 under a full cloud deck vs L8-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 under a full cloud deck vs L8-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 vs itself rotated 90\\xb0-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[L8 vs itself rotated 90\\xb0-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[Landsat-7 RGB vs S2-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[Landsat-7 RGB: two places-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs S2 elsewhere-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs S2 elsewhere-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs S2 elsewhere-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs S2 elsewhere-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs clouded S2 NIR-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs clouded S2 NIR-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs clouded S2 NIR-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VH vs clouded S2 NIR-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VV vs the L8 cumulus field-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VV vs the L8 cumulus field-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VV vs the L8 cumulus field-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 VV vs the L8 cumulus field-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs L8 red-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs L8 red-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs L8 red-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs L8 red-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs smooth noise-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs smooth noise-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs smooth noise-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S1 chip vs smooth noise-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 B05: two places-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 B05: two places-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 B11 vs S2 B8A elsewhere-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself mirrored-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself mirrored-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself mirrored-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself mirrored-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself upside down-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself upside down-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself upside down-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[S2 vs itself upside down-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[constant vs L8-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[constant vs L8-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[constant vs L8-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[gaussian noise vs S2-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[noise vs noise-classical]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[noise vs noise-sift]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[noise vs noise-structural]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[noise vs noise-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[smooth noise vs S2-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[smooth noise vs smooth noise-ufm]',
    'tests/trust/test_refusals.py::test_unmatchable_pair_is_refused_and_nothing_is_written[uniform noise vs L8-ufm]',
})


def _slow_key(nodeid: str) -> bool:
    return (nodeid in SLOW_TESTS or nodeid.split("[")[0] in SLOW_TESTS
            or nodeid.split("::")[0] in SLOW_FILES)


@pytest.hookimpl(tryfirst=True)  # before -m deselects by the marks
def pytest_collection_modifyitems(config, items):
    for item in items:
        if _slow_key(item.nodeid):
            item.add_marker(pytest.mark.slow)
    if strict() and not any("::" in str(a) for a in config.args):
        files = {i.nodeid.split("::")[0] for i in items}
        known = {i.nodeid for i in items} | {i.nodeid.split("[")[0] for i in items}
        stale = sorted(n for n in SLOW_TESTS if n.split("::")[0] in files and n not in known)
        if stale:
            raise pytest.UsageError(f"tests/conftest.py SLOW_TESTS names tests that no longer exist: {stale}")


def pytest_report_header(config):
    return f"{STRICT_ENV}: {'on (a skip is a failure)' if strict() else 'off (skips allowed, with their reasons)'}"


@pytest.fixture(scope="session")
def shared_data():
    root = data_root()
    if root is None:
        pytest.skip("../shared/data is absent (set UFM_COREG_DATA to the shared data folder to run this test)")
    return root
