"""Matcher options take effect: each public option, given to the engine as
``CoregConfig.matching.matcher_options``, changes what the engine produces; so does each field of
the UFM matcher's scene preset that acts in scene tiles, given as ``preset`` (from Python: a
:class:`~ufm_coreg.matching.presets.MatcherPreset`; the engine still sets its ``guided_step``).

Every case runs ``coregister`` on a small synthetic pair (``ufm_coreg.demo``: 256 px, a 4.2 px
misregistration) with one option changed from the matcher's default and compares the run with the
same matcher's default run: the tiles' match counts, the GCPs (positions and confidences), the
pair-level search and the outcome (match counts are the tiles' own: a tile that found too little and
was searched again at pair level counts its first search). Where the option's meaning fixes the direction (a denser lattice
gives more matches, a search smaller than the true shift finds nothing in the tiles), the case
asserts it; otherwise it asserts that the result differs. An engine that built its matcher without
the options would give the default run every time and fail every case.

``test_every_public_option_has_a_case`` keeps the table complete: each option of a matcher's registry
entry (what ``check_matcher_options`` accepts) and each field of the UFM preset has a case here or a
stated reason in ``NO_CASE``. A field of the preset given as an option is a one-line error.
"""
from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from ufm_coreg.api import coregister
from ufm_coreg.errors import ConfigError, CoregistrationError
from ufm_coreg.matching.presets import PRESET_FIELDS, PRESETS, MatcherPreset, resolve_preset

SIZE = 256
slow = pytest.mark.slow


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """The demo pair and variants of its moving raster: a nodata hole, inverted contrast, strong noise."""
    import rasterio

    from ufm_coreg.demo import make_demo_pair

    d = tmp_path_factory.mktemp("options")
    pair = make_demo_pair(d, size=SIZE)
    with rasterio.open(pair.moving) as src:
        data, prof = src.read(1), src.profile
    holed = data.copy()
    holed[100:150, 90:170] = 0
    with rasterio.open(d / "holed.tif", "w", **{**prof, "nodata": 0}) as dst:
        dst.write(holed, 1)
    with rasterio.open(d / "inverted.tif", "w", **prof) as dst:
        dst.write((65535 - data.astype(np.int64)).astype(np.uint16), 1)
    noisy = data + np.random.default_rng(0).normal(0.0, 0.5 * data.std(), data.shape)
    with rasterio.open(d / "noisy.tif", "w", **prof) as dst:
        dst.write(np.clip(noisy, 0, 65535).astype(np.uint16), 1)
    return {"plain": pair.moving, "holed": str(d / "holed.tif"), "inverted": str(d / "inverted.tif"),
            "noisy": str(d / "noisy.tif"),
            "reference": pair.reference}


_RUNS: dict = {}


def _run(inputs, matcher, options, moving="plain"):
    """The outcome of one engine run, as plain values (memoised: the default runs are shared)."""
    key = (matcher, tuple(sorted(options.items())), moving)
    if key not in _RUNS:
        try:
            # the cloud screen off: the demo texture's bright ridges are no clouds, and masks are not under test
            res = coregister(inputs[moving], inputs["reference"], matcher=matcher, matcher_options=dict(options),
                             cloud_screen=False)
        except CoregistrationError as e:  # a refusal carries its result; a run that fitted nothing does not
            res = getattr(e, "result", None)
            if res is None:
                _RUNS[key] = {"status": "failed", "error": type(e).__name__, "n_matches": 0,
                              "fingerprint": ("failed",)}
        if key not in _RUNS:
            rep = res.report
            # the tiles' own matches: a tile searched again at pair level counts what its first search found
            first = {p["tile_id"]: p["n_before"] for p in rep.get("pair_search") or []}
            tiles = tuple(int(first.get(t["id"], t.get("n_matches", 0))) for t in rep["tiles"]["items"])
            g = res.gcps
            # the pair-level search's outcome without its timing (a run-to-run difference that is no result)
            searched = tuple((p["tile_id"], p["n_before"], p["n_after"], p.get("chosen"))
                             for p in rep.get("pair_search") or [])
            _RUNS[key] = {
                "status": res.status, "n_matches": sum(tiles), "n_gcps": len(g),
                "pair_search": searched, "options": rep["matcher"]["options"],
                "fingerprint": (res.status, tiles, g.mov_xy.tobytes(), g.ref_xy.tobytes(),
                                g.confidence.tobytes(), searched),
            }
    return _RUNS[key]


def differs(base, run):
    return run["fingerprint"] != base["fingerprint"]


def more_matches(base, run):
    return run["n_matches"] > base["n_matches"]


def fewer_matches(base, run):
    return run["n_matches"] < base["n_matches"]


def tiles_found_too_little(base, run):
    """The tiles' own search missed the shift: the engine searched the pair again, or refused, or failed."""
    return not base["pair_search"] and (bool(run["pair_search"]) or run["status"] in ("failed", "refused"))


def scene(**fields) -> MatcherPreset:
    """The scene preset (what the engine's tiles run) with ``fields`` changed."""
    return dataclasses.replace(PRESETS["scene"], **fields)


#: (matcher, options, moving raster variant, expectation[, baseline options]); the baseline is the run of
#: that matcher on the same variant with the baseline options (default: none, the matcher's defaults).
CASES = [
    # classical phase correlation
    ("classical", {"patch_size": 32}, "plain", more_matches),
    ("classical", {"step": 16}, "plain", more_matches),
    # (its Fourier re-cut rounds follow the displacement beyond the integer search: the 4.2 px are still found)
    ("classical", {"max_shift": 0.0, "search_radius": 1}, "plain", differs),
    ("classical", {"search_radius": 1}, "plain", differs),
    ("classical", {"representation": "orientation"}, "plain", differs),
    ("classical", {"sigma": 3.0}, "plain", differs),
    ("classical", {"whiten": 0.0}, "plain", differs),
    ("classical", {"whiten_floor": 2.0}, "plain", differs),
    ("classical", {"weighting": "phase"}, "plain", differs),
    ("classical", {"resample_iterations": 0}, "plain", differs),
    ("classical", {"min_confidence": 0.5}, "plain", fewer_matches),
    ("classical", {"min_valid": 0.3}, "holed", more_matches),
    ("classical", {"sigma2_scale": 10.0}, "plain", differs),
    ("classical", {"allow_inversion": False}, "inverted", fewer_matches),
    ("classical", {"global_whiten": 0.0, "max_shift": 6.0, "search_radius": 1}, "plain", differs),
    ("classical", {"masked_iterations": 0}, "holed", differs),
    # structural (CFOG templates)
    ("structural", {"template_size": 48}, "plain", more_matches),
    ("structural", {"step": 16}, "plain", more_matches),
    ("structural", {"max_shift": 0.0, "search_radius": 2}, "plain", tiles_found_too_little),
    ("structural", {"search_radius": 3, "max_shift": 0.0}, "plain", differs),
    ("structural", {"orientations": 3}, "plain", differs),
    ("structural", {"sigma": 2.0}, "plain", differs),
    ("structural", {"cell_sigma": 3.0}, "plain", differs),
    ("structural", {"min_confidence": 0.7}, "noisy", fewer_matches),
    ("structural", {"min_valid": 0.3}, "holed", differs),
    # OpenCV baselines
    ("sift", {"max_keypoints": 100}, "plain", fewer_matches),
    ("sift", {"ratio": 0.5}, "plain", fewer_matches),
    ("sift", {"mutual": False}, "plain", more_matches),
    ("sift", {"erode": 40}, "holed", fewer_matches),
    ("orb", {"max_keypoints": 100}, "plain", fewer_matches),
    ("orb", {"ratio": 0.6}, "plain", fewer_matches),
    ("orb", {"mutual": False}, "plain", more_matches),
    ("orb", {"erode": 40}, "holed", fewer_matches),
    ("akaze", {"max_keypoints": 100}, "plain", fewer_matches),
    ("akaze", {"ratio": 0.6}, "plain", fewer_matches),
    ("akaze", {"mutual": False}, "plain", more_matches),
    ("akaze", {"erode": 40}, "holed", fewer_matches),
    # UFM (the shipped default weights), in the engine's scene-tile regime
    ("ufm", {"max_side": 128}, "plain", differs),
    ("ufm", {"threshold": 0.9}, "plain", differs),
    ("ufm", {"max_matches": 20}, "plain", differs),
    # the full pair-level cascade on every tile
    ("ufm", {"preset": "pair"}, "plain", differs),
    # fields of the scene preset that act in scene tiles, through the preset
    ("ufm", {"preset": scene(refine=None)}, "plain", differs),
    # (guided re-matching replaces the network's matches only where more of it agrees with one homography:
    # on this pair at the network's full size it does not, at 128 px it does)
    ("ufm", {"max_side": 128, "preset": scene(guided=False)}, "plain", differs, {"max_side": 128}),
    ("ufm", {"preset": scene(fine_template=32)}, "plain", differs),
]
#: the fast lane keeps one case per matcher family; the rest run in the full suite
FAST = {("classical", "patch_size"), ("classical", "max_shift"), ("structural", "step"), ("sift", "max_keypoints")}

#: options without a case above, and why
NO_CASE = {
    ("sift", "max_shift"): "ignored by the OpenCV baselines (documented in matching.registry.get_matcher)",
    ("orb", "max_shift"): "ignored by the OpenCV baselines",
    ("akaze", "max_shift"): "ignored by the OpenCV baselines",
}
#: UFM options and preset fields without an engine case: a UFM engine run costs 5-20 s on this machine's
#: CPU, so the table keeps those that act in the engine's scene tiles; these are exercised on the matcher
#: itself (tests/model/test_matcher.py, tests/geo/test_guided.py) or only change speed
UFM_NOT_IN_THE_ENGINE_TABLE = {
    "amp": "speed only (CUDA autocast; CPU runs in float32)", "threads": "speed only",
    "batch_size": "speed only (pairs per forward pass)", "max_shift": "the network's own search is not bounded by it",
    "refine_template": "matcher level", "refine_radius": "matcher level", "guided_template": "matcher level",
    "guided_step": "the engine sets it from the tile count (tests/engine/test_engine_pipeline.py)",
    "verify_px": "no effect on this pair's tiles (every match lies within 1 px of its homography)",
    "structural_hypothesis": "off in scene tiles", "hypothesis_max_shift": "off in scene tiles",
    "scale_hypothesis": "off in scene tiles", "hypothesis_sides": "off in scene tiles",
    "hypothesis_gate": "gates the hypotheses, which are off in scene tiles",
    "recheck": "off in scene tiles", "recheck_sides": "off in scene tiles", "recheck_structural": "off in scene tiles",
    "fine_step": "matcher level", "fine_radius": "matcher level", "crop_to_valid": "off in scene tiles",
    "crop_margin": "off in scene tiles", "common_scale": "scene tiles are the same size",
    "guided_settle": "off in scene tiles (speed only: tests/geo/test_pair_speed.py)",
    "box_search": "off in scene tiles (the same surfaces to float rounding: tests/geo/test_pair_speed.py)",
    "fine_settle_px": "the fine pass is off in scene tiles",
}


def _label(k, v) -> str:
    return f"{k}={v}" if not isinstance(v, MatcherPreset) else f"{k}={str(v).replace(' ', '')}"


def _params():
    out = []
    for m, opts, moving, expect, *base in CASES:
        name = f"{m}-{'+'.join(_label(k, v) for k, v in opts.items())}-{moving}"
        fast = any((m, k) in FAST for k in opts)
        out.append(pytest.param(m, opts, moving, expect, base[0] if base else {}, id=name,
                                marks=() if fast else slow))
    return out


@pytest.mark.parametrize("matcher,options,moving,expect,base_options", _params())
def test_the_option_changes_the_result(inputs, matcher, options, moving, expect, base_options):
    base = _run(inputs, matcher, base_options, moving)
    run = _run(inputs, matcher, options, moving)
    assert base["status"] != "failed", base
    if run["status"] != "failed":  # the report names the options the matcher was built with
        for k, v in options.items():
            if k == "preset":  # the preset given, with the guided step the engine set from its tiles
                got = run["options"][k]
                assert got == dataclasses.replace(resolve_preset(v), guided_step=got.guided_step), got
            else:
                assert run["options"][k] == v
    assert expect(base, run), {k: v for k, v in run.items() if k != "fingerprint"} | {
        "base": {k: v for k, v in base.items() if k != "fingerprint"}}


def _constructor_options(matcher):
    from ufm_coreg.matching.registry import _matcher_class

    params = set(inspect.signature(_matcher_class(matcher).__init__).parameters)
    return params - {"self", "model", "device", "args", "kwargs"}


def test_the_registry_lists_each_matchers_constructor_options():
    """The registry's table is the matchers' public options: each entry's options are its class's
    keywords (UFM's: the network's settings and the preset, about ten)."""
    from ufm_coreg.matching.registry import MATCHER_TABLE

    for name, entry in MATCHER_TABLE.items():
        assert set(entry.options) == _constructor_options(name), name
    assert not set(MATCHER_TABLE["ufm"].options) & set(PRESET_FIELDS)
    from ufm_coreg.matching.ufm import Matcher

    assert len(inspect.signature(Matcher).parameters) == 10  # model and the nine options


def _covered():
    """(matcher, option) pairs with an engine case; for UFM also ("ufm", field) for each preset field
    a case changes from the scene preset."""
    out = set()
    for m, opts, *_ in CASES:
        for k, v in opts.items():
            out.add((m, k))
            if k == "preset" and isinstance(v, MatcherPreset):
                out |= {(m, f) for f in PRESET_FIELDS if getattr(v, f) != getattr(PRESETS["scene"], f)}
    return out


def test_every_public_option_has_a_case():
    from ufm_coreg.matching.registry import MATCHER_TABLE

    covered = _covered()
    missing = []
    for m in ("classical", "structural", "sift", "orb", "akaze"):
        for k in sorted(set(MATCHER_TABLE[m].options) | {"max_shift"}):
            if (m, k) not in covered and (m, k) not in NO_CASE:
                missing.append(f"{m}.{k}")
    for k in sorted(set(MATCHER_TABLE["ufm"].options) | set(PRESET_FIELDS)):
        if ("ufm", k) not in covered and k not in UFM_NOT_IN_THE_ENGINE_TABLE:
            missing.append(f"ufm.{k}")
    assert not missing, f"matcher options without a test that they change the result: {missing}"
    # every reason names an option or a preset field that exists
    assert set(UFM_NOT_IN_THE_ENGINE_TABLE) <= set(MATCHER_TABLE["ufm"].options) | set(PRESET_FIELDS)


@pytest.mark.parametrize("options,expected", [
    ({"guided_step": 24}, "matcher option 'guided_step' is a field of the UFM matcher's preset, not an option"),
    ({"recheck": None}, "matcher option 'recheck' is a field of the UFM matcher's preset"),
    ({"preset": "tiles"}, "matcher option preset must be one of pair, scene, got 'tiles'"),
    ({"stepp": 1}, "matcher ufm has no option 'stepp'; its options: amp, batch_size, max_matches"),
])
def test_a_preset_field_or_unknown_option_is_a_one_line_error(inputs, options, expected):
    """Given to the engine, a field of the UFM preset is refused before any tile is matched: one line
    naming the option, saying it is a preset field and how to set it from Python."""
    with pytest.raises(ConfigError) as e:
        coregister(inputs["plain"], inputs["reference"], matcher="ufm", matcher_options=options, cloud_screen=False)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(expected), msg
    if "is a field" in expected:
        assert "dataclasses.replace(PRESETS['scene']" in msg and "preset=pair|scene" in msg, msg
