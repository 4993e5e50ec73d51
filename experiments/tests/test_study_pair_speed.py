"""The pair-speed study and the stage profile (experiments/study_pair_speed.py,
profile_pair_stages.py): the "before" variant switches off exactly the pair preset's speed settings,
variants and options parse as the preset expects, and the stage clock times nested stages by path."""
from __future__ import annotations

import dataclasses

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
