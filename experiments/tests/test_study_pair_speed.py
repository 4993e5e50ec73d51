"""The pair-speed study and the stage profile (experiments/study_pair_speed.py,
profile_pair_stages.py): the "before" variant switches off exactly the pair preset's speed settings,
variants and options parse as the preset expects, and the stage clock times nested stages by path."""
from __future__ import annotations

import dataclasses
import types

import pytest
from _experiments import load_experiment

from ufm_coreg.matching.presets import PRESETS, split_options


@pytest.fixture(scope="module")
def study():
    return load_experiment("study_pair_speed")


@pytest.fixture(scope="module")
def profile():
    return load_experiment("profile_pair_stages")


def test_before_is_the_pair_preset_without_its_speed_settings(study):
    before = dataclasses.replace(PRESETS["pair"], **study.BEFORE)
    differs = {f.name for f in dataclasses.fields(before) if getattr(before, f.name) != getattr(PRESETS["pair"], f.name)}
    assert differs == {"box_search", "guided_settle", "fine_settle_px"}
    assert (before.box_search, before.guided_settle, before.fine_settle_px) == (False, None, None)


def test_variants_and_options_parse_to_preset_values(study, profile):
    assert study._variant("settle25:guided_settle=0.25") == ("settle25", {"guided_settle": 0.25})
    assert study._variant("box:guided_settle=none,fine_settle_px=none,box_search=true") == (
        "box", {"guided_settle": None, "fine_settle_px": None, "box_search": True})
    opts = split_options(dict([profile._option("box_search=false"), profile._option("fine_step=12")], threads=1))
    assert opts["threads"] == 1 and opts["preset"].box_search is False and opts["preset"].fine_step == 12


def test_the_stage_clock_times_nested_stages_by_path(profile):
    clock = profile.StageClock()
    inner = clock._wrap(lambda: 1, "inner")
    outer = clock._wrap(lambda: inner() + inner(), "outer")
    assert outer() == 2
    out = clock.take()
    assert set(out) == {"outer", "outer/inner"} and out["outer/inner"]["calls"] == 2 and out["outer"]["calls"] == 1
    assert clock.take() == {}


def test_variant_keys_split_into_preset_fields_matcher_options_and_rules(study):
    name, fields = study._variant("combo:max_matches=500,max_side=320,recheck_sides=512+224,guided_radius2=4")
    assert name == "combo" and fields["recheck_sides"] == (512, 224)
    preset, options, rules = study.split_variant(fields)
    assert preset == {"recheck_sides": (512, 224)} and options == {"max_matches": 500, "max_side": 320}
    assert rules == {"guided_radius2": 4}
    assert dataclasses.replace(PRESETS["pair"], **study.split_variant(study._variant("r:recheck_sides=512")[1])[0]
                               ).recheck_sides == (512,)
    with pytest.raises(ValueError, match="max_match"):
        study.split_variant({"max_match": 5})


def test_the_radius_rule_searches_each_guided_pass_at_its_radius(study, monkeypatch):
    from ufm_coreg.matching.structural import StructuralMatcher

    seen = []
    monkeypatch.setattr(study, "_match_resampled", lambda sm, *a, **kw: seen.append(sm.search_radius))
    sm = StructuralMatcher(template_size=64, step=16, max_shift=0, search_radius=8)
    study._match_resampled_radii(sm)  # no rule running (the fine pass, the shipped matcher): as given
    monkeypatch.setitem(study._RADII, "radii", (4, 3))
    monkeypatch.setitem(study._RADII, "pass", 0)
    for _ in range(3):
        study._match_resampled_radii(sm)
    assert seen == [8, 4, 3, 3] and sm.search_radius == 8


def test_the_recheck_gate_rule_confirms_a_widely_supported_first_set(study, monkeypatch):
    import numpy as np

    from ufm_coreg.matching.base import MatchResult
    from ufm_coreg.matching.ufm import Matcher

    monkeypatch.setattr(Matcher, "_check", lambda self, *a: {"windows": 2, "confirmed": False})
    m = object.__new__(Matcher)
    m.preset = PRESETS["pair"]
    study.apply_rules(m, {"recheck_gate": 0.25})
    valid = np.ones((160, 160), bool)  # 100 templates of 16 px
    prepared = (types.SimpleNamespace(valid=valid), types.SimpleNamespace(valid=valid))
    res = MatchResult.empty()
    res.extras["guided_agree"] = 30
    assert m._check(None, ("optical", "optical"), prepared, res) == {"windows": 2, "confirmed": True,
                                                                     "study_gated": 0.3}
    res.extras["guided_agree"] = 20
    assert m._check(None, ("optical", "optical"), prepared, res)["confirmed"] is False


def test_markdown_lists_every_category_matcher_and_pair(study):
    row = lambda m, t, ce: {"matcher": m, "category": "Nighttime", "id": "141", "time_s": t,  # noqa: E731
                            "corner_error": ce, "cpu_s": t, "mma": [0.5] * 10, "success": ce < 10, "n_matches": 10,
                            "n_inliers": 8, "H_rmse": 1.0, "V_rmse": 1.0, "HV_rmse": 1.0}
    rows = [row("sift", 1.0, 20.0), row("after", 4.0, 2.0), row("mm500", 2.5, 2.5)]
    summary, ratio = study.summarise(rows, ["sift", "after", "mm500"])
    assert ratio == {"after": 4.0, "mm500": 2.5}
    text = study.markdown({"summary": summary, "median_time_over_sift": ratio, "median_sift_s": 1.0, "pairs": rows})
    assert "| Nighttime (1) |" in text and "| **overall** (1) |" in text
    assert "| 4.00× | 2.50× | 1× (median 1.00 s) |" in text
    assert "| Nighttime 141 | 1.00 | 2.00, 4.0× | 2.50, 2.5× |" in text


def test_skip_leaves_out_the_first_pairs_of_each_category(study):
    specs = [types.SimpleNamespace(category=c, id=i) for c, i in
             [("A", "1"), ("A", "2"), ("A", "3"), ("B", "1"), ("B", "2"), ("C", "1")]]
    assert [(s.category, s.id) for s in study.skip_first(specs, 1)] == [("A", "2"), ("A", "3"), ("B", "2")]
    assert study.skip_first(specs, 0) == specs


def test_a_variant_reaches_the_matcher_as_options_preset_fields_and_rules(study, monkeypatch):
    from ufm_coreg.matching.ufm import Matcher

    got = {}

    def fake_build(name, ufm_options):
        got.update(name=name, **ufm_options)
        m = object.__new__(Matcher)
        m.preset = ufm_options["preset"]
        return m

    monkeypatch.setattr(study, "build_matcher", fake_build)
    m = study.build_variant({"max_matches": 500, "max_side": 320, "recheck_sides": 512, "recheck_gate": 0.25}, 1)
    assert got["name"] == "ufm" and got["max_matches"] == 500 and got["max_side"] == 320 and got["threads"] == 1
    assert got["preset"].recheck_sides == (512,) and got["preset"] == dataclasses.replace(PRESETS["pair"], recheck_sides=512)
    assert "_check" in vars(m) and "_guide" not in vars(m)  # the rule patched into this instance only


def test_the_recheck_without_structural_rule_keeps_the_sar_pairs_structural_set(study, monkeypatch):
    from ufm_coreg.matching.ufm import Matcher

    monkeypatch.setattr(Matcher, "_structural", lambda self, *a: "structural set")
    m = object.__new__(Matcher)
    m.preset = PRESETS["pair"]
    study.apply_rules(m, {"recheck_structural": False})
    assert len(m._structural(None, ("optical", "optical"), None, None)) == 0  # a recheck's: empty
    assert m._structural(None, ("sar", "optical"), None, None) == "structural set"  # the hypothesis's
