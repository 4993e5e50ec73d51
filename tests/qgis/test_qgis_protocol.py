"""The bridge's contract with the engine's ``--json`` summary, against fake_engine.py: the protocol
version is checked, the files of a run are the summary's ``outputs`` (nothing else is loaded or
kept), matcher options with commas in their values reach the engine whole, and the verdict's
reason and warning codes are worded by the plugin (texts.VERDICT_TEXTS), with the engine's message
for a code it does not word.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("qgis.core", reason="qgis is not importable; tests/qgis run under /usr/bin/python3")

from qgis.core import QgsProcessingException  # noqa: E402

from qgis_helpers import RecordingFeedback, write_tif  # noqa: E402

pytestmark = pytest.mark.qgis

GT = (500000.0, 10.0, 0.0, 4000000.0, 0.0, -10.0)


@pytest.fixture
def pair(tmp_path):
    img = (np.arange(64 * 64).reshape(64, 64) % 251).astype(np.uint8)
    return write_tif(tmp_path / "mov.tif", img, GT), write_tif(tmp_path / "ref.tif", img, GT)


def _run(params, feedback=None, context=None):
    import processing

    kwargs = {"context": context} if context is not None else {}
    return processing.run("ufm:coregister", params, feedback=feedback or RecordingFeedback(), **kwargs)


# ---------------------------------------------------------------- protocol version


@pytest.mark.parametrize("version,found,fix", [
    ("none", "printed a --json summary without a protocol version", "update the ufm-coreg package"),
    ("0", "printed a --json summary of protocol 0", "update the ufm-coreg package"),
    ("2", "printed a --json summary of protocol 2", "update the UFM co-registration plugin to a version "
                                                   "that reads protocol 2"),
    ("nosummary", "printed no --json summary", "update the ufm-coreg package"),
])
def test_a_summary_of_another_protocol_fails_the_run_and_loads_nothing(
        fake_engine, pair, tmp_path, monkeypatch, version, found, fix):
    fake_engine.mode("ok")
    monkeypatch.setenv("FAKE_UFM_PROTOCOL", version)
    moving, reference = pair
    out = tmp_path / "out"
    out.mkdir()
    paths = {"OUTPUT": str(out / "a.tif"), "GCPS": str(out / "a.gpkg"), "REPORT": str(out / "a.report.json")}
    fb = RecordingFeedback()
    with pytest.raises(QgsProcessingException) as info:
        _run({"MOVING": moving, "REFERENCE": reference, **paths}, fb)
    message = str(info.value)
    assert message.startswith(
        f"The ufm-coreg engine {fake_engine.path} (version 0.0.1-fake) {found}; this plugin reads "
        f"summary protocol 1, so the run's result is not used: {fix}"), message
    assert "\n" not in message and message.endswith(".")
    # failed: what the engine wrote is removed (no layer can be loaded from it), and the summary
    # that was not understood is not logged as the run's verdict
    assert os.listdir(out) == [], os.listdir(out)
    assert not [i for i in fb.infos if i.startswith("ufm-coreg: verdict")], fb.infos


def test_the_expected_protocol_is_the_engines():
    from ufm_coreg_qgis.engine import SUMMARY_PROTOCOL, protocol_problem

    assert SUMMARY_PROTOCOL == 1
    assert protocol_problem({"protocol": 1, "outputs": {}}) is None
    assert protocol_problem({"protocol": True}) is not None  # not a version number
    assert protocol_problem({"protocol": "1"}) is not None
    assert protocol_problem({}).startswith("The ufm-coreg engine printed no --json summary")


def test_a_failure_summary_of_another_protocol_is_a_protocol_error(fake_engine, pair, tmp_path, monkeypatch):
    fake_engine.mode("error")
    monkeypatch.setenv("FAKE_UFM_PROTOCOL", "2")
    moving, reference = pair
    fb = RecordingFeedback()
    with pytest.raises(QgsProcessingException, match="printed a --json summary of protocol 2; this plugin "
                                                     "reads summary protocol 1"):
        _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif")}, fb)
    # the engine's own message still reaches the log
    assert any(e.startswith("ufm-coreg: the rasters do not overlap") for e in fb.errors), fb.errors


def test_a_crash_without_summary_keeps_the_crash_message(fake_engine, pair, tmp_path):
    fake_engine.mode("crash")
    moving, reference = pair
    with pytest.raises(QgsProcessingException) as info:
        _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif")})
    assert str(info.value) == "the ufm-coreg engine failed (exit status 1): ZeroDivisionError: division by zero"


# ---------------------------------------------------------------- outputs from the summary


def test_a_tile_map_the_run_did_not_list_is_not_loaded(fake_engine, pair, tmp_path, monkeypatch):
    """The engine's tile map path next to the report exists and even changes during the run, but the
    summary does not list it: it is not this run's, so it is neither returned nor announced."""
    fake_engine.mode("ok")
    monkeypatch.setenv("FAKE_UFM_STRAY_TILE_MAP", "1")
    moving, reference = pair
    stray = tmp_path / "r.tiles.geojson"
    stray.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    fb = RecordingFeedback()
    res = _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif"),
                "REPORT": str(tmp_path / "r.report.json")}, fb)
    assert stray.exists()  # rewritten during the run (a file time would say "new")
    assert "TILE_MAP" not in res or res["TILE_MAP"] is None, res
    assert not [i for i in fb.infos if "per-tile map" in i], fb.infos
    assert res["REPORT"] == str(tmp_path / "r.report.json")


def test_a_tile_map_the_run_lists_is_returned_and_announced(fake_engine, pair, tmp_path):
    fake_engine.mode("coded")  # aligned-with-warnings: the engine writes the tile map next to the report
    moving, reference = pair
    fb = RecordingFeedback()
    res = _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif"),
                "REPORT": str(tmp_path / "r.report.json")}, fb)
    tile_map = str(tmp_path / "r.tiles.geojson")
    assert res["TILE_MAP"] == tile_map and os.path.isfile(tile_map), res
    assert f"ufm-coreg: per-tile map (where matching worked): {tile_map}" in fb.infos, fb.infos
    assert res["OUTPUT"] == str(tmp_path / "a.tif") and res["REPORT"] == str(tmp_path / "r.report.json")


def test_a_report_the_run_did_not_list_is_not_returned(fake_engine, pair, tmp_path):
    """No report asked for and none listed: REPORT is empty, also when a file lies at the engine's
    default report path (an earlier run's)."""
    fake_engine.mode("ok")
    moving, reference = pair
    res = _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif")})
    assert res["REPORT"] is None, res
    (tmp_path / "a.report.json").write_text("{}")  # an old report at the default path: not this run's
    res = _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif")})
    assert res["REPORT"] is None, res


def test_a_file_asked_for_but_not_listed_fails_the_run(fake_engine, pair, tmp_path, monkeypatch):
    """The raster exists at the path asked for, but the summary lists no outputs: success is not
    believed (the fake's protocol-1 summary with an emptied outputs list)."""
    import ufm_coreg_qgis.engine as engine

    fake_engine.mode("ok")
    moving, reference = pair
    real = engine.declared_outputs
    monkeypatch.setattr(engine, "declared_outputs", lambda summary: {
        k: v for k, v in real(summary).items() if k != "points"})
    with pytest.raises(QgsProcessingException, match="reported success but did not write .*a.points"):
        _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif"),
              "POINTS": str(tmp_path / "a.points")})


@pytest.mark.parametrize("version", ["1", "none"])
def test_a_refused_run_keeps_what_its_summary_or_report_lists(fake_engine, pair, tmp_path, monkeypatch,
                                                              version):
    """Refused: the report and tile map are kept because the engine lists them (in the summary, or,
    for a failure summary without outputs, in the report it names); the partial raster and GCP file
    it left are not listed and are removed."""
    fake_engine.mode("refused")
    monkeypatch.setenv("FAKE_UFM_PROTOCOL", version)
    moving, reference = pair
    out = tmp_path / "out"
    out.mkdir()
    fb = RecordingFeedback()
    with pytest.raises(QgsProcessingException, match="^refused: fake: no match in 9 tiles"):
        _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(out / "a.tif"),
              "GCPS": str(out / "a.gpkg"), "REPORT": str(out / "a.report.json")}, fb)
    assert sorted(os.listdir(out)) == ["a.report.json", "a.tiles.geojson"]
    assert [i for i in fb.infos if i.startswith("Kept for inspection")] == [
        f"Kept for inspection: {out / 'a.report.json'}", f"Kept for inspection: {out / 'a.tiles.geojson'}"]


def test_declared_outputs_reads_only_what_the_engine_lists(tmp_path):
    from ufm_coreg_qgis.engine import declared_outputs, same_file

    assert declared_outputs({"protocol": 1, "outputs": {"raster": "/x/a.tif", "report": None}}) == {
        "raster": "/x/a.tif"}
    assert declared_outputs({"protocol": 1}) == {}
    assert declared_outputs({}) == {}
    report = tmp_path / "r.json"
    report.write_text(json.dumps({"outputs": {"raster": {"size": [1, 1]}, "tile_map": "/x/r.tiles.geojson"}}))
    # a failure summary without outputs: the report it names lists them (a raster entry that is not a
    # path is not a file)
    assert declared_outputs({"report": str(report)}) == {"tile_map": "/x/r.tiles.geojson",
                                                         "report": str(report)}
    assert declared_outputs({"report": str(tmp_path / "absent.json")}) == {}
    link = tmp_path / "link.json"
    link.symlink_to(report)
    assert same_file(str(link), str(report)) and not same_file(str(report), None)


# ---------------------------------------------------------------- matcher options with commas


@pytest.mark.parametrize("text,entries", [
    ("hypothesis_sides=224,192", ["hypothesis_sides=224,192"]),
    ("a=1, b=[2,3]", ["a=1", "b=[2,3]"]),
    ("a=1, b=[2, 3]", ["a=1", "b=[2, 3]"]),
    ("hypothesis_sides=224,192 max_side=none", ["hypothesis_sides=224,192", "max_side=none"]),
    ("hypothesis_sides=224,192,guided=false", ["hypothesis_sides=224,192", "guided=false"]),
    ("max_side=none  guided_step=24", ["max_side=none", "guided_step=24"]),
    ("guided=false; max_side=256", ["guided=false", "max_side=256"]),
    ("max_side = 256", ["max_side=256"]),
    ("name='a b, c=d' x.y=2", ["name='a b, c=d'", "x.y=2"]),
    ("a=1,", ["a=1"]),
    ("  ", []),
    (None, []),
])
def test_split_matcher_options(text, entries):
    from ufm_coreg_qgis.engine import split_matcher_options

    assert split_matcher_options(text) == entries


@pytest.mark.parametrize("text,bad", [
    ("max_side=256 guided", "guided"),
    ("=5", "=5"),
    ("a=1 , 7", "7"),
    ("hypothesis_sides=224 192", "192"),
    ("2x=1", "2x=1"),
])
def test_split_matcher_options_names_the_malformed_entry(text, bad):
    from ufm_coreg_qgis.engine import split_matcher_options

    with pytest.raises(ValueError) as info:
        split_matcher_options(text)
    assert str(info.value) == bad


def test_options_with_commas_reach_the_engine_one_by_one(fake_engine, pair, tmp_path):
    fake_engine.mode("ok")
    moving, reference = pair
    _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif"),
          "MATCHER_OPTIONS": "hypothesis_sides=224,192, a=1, b=[2,3] max_side=none"})
    argv = fake_engine.calls()[-1]["argv"]
    given = [argv[i + 1] for i, a in enumerate(argv) if a == "--matcher-option"]
    assert given == ["hypothesis_sides=224,192", "a=1", "b=[2,3]", "max_side=none"], argv


def test_a_malformed_option_is_one_line_naming_it(fake_engine, pair, tmp_path):
    fake_engine.mode("ok")
    moving, reference = pair
    before = len(fake_engine.calls())
    with pytest.raises(QgsProcessingException) as info:
        _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif"),
              "MATCHER_OPTIONS": "hypothesis_sides=224 192"})
    message = str(info.value)
    assert message.startswith("Matcher options: '192' is not KEY=VALUE (e.g. ") and "\n" not in message
    assert len(fake_engine.calls()) == before


# ---------------------------------------------------------------- verdict codes in the plugin's words


def test_verdict_text_words_known_codes_with_their_data():
    from ufm_coreg_qgis.texts import VERDICT_TEXTS, verdict_text

    assert verdict_text({"code": "limited_independent_gcps", "n": 8, "recommended": 12}) == (
        "only 8 independent tie points (12 or more recommended): the fit rests on little evidence")
    assert verdict_text({"code": "limited_independent_gcps", "n": 8}) == (  # the next template
        "only 8 independent tie points: the fit rests on little evidence")
    assert verdict_text({"code": "few_independent_gcps", "n": 3, "merged": 2, "minimum": 6}) == (
        "only 3 independent tie points (after merging 2 duplicates), fewer than the 6 required")
    assert verdict_text({"code": "small_coverage", "hull_fraction": 0.125, "kind": "affine",
                         "minimum": 0.25}) == ("the tie points span 12.5% of the overlap, too little to fit "
                                               "the affine transform (at least 25%)")
    assert verdict_text({"code": "empty_quadrants", "quadrants": ["north-east", "south-west"]}) == (
        "no tie point in the north-east, south-west quadrant(s) of the overlap")
    # translated before the data fill it
    translations = {"only {n} independent tie points: the fit rests on little evidence":
                    "{n} points de liaison indépendants seulement"}
    assert verdict_text({"code": "limited_independent_gcps", "n": 8}, lambda t: translations.get(t, t)) == (
        "8 points de liaison indépendants seulement")
    # the engine's message where the plugin has no words: unknown code, "other", data missing or of
    # the wrong kind, no code object
    assert "other" not in VERDICT_TEXTS
    for item in ({"code": "other"}, {"code": "not_a_code", "n": 1}, {"code": "few_independent_gcps"},
                 {"code": "partial_coverage", "hull_fraction": "most"}, {}, None, "few_independent_gcps",
                 {"code": "warnings_not_accepted", "warnings": ["limited_independent_gcps"]}):
        assert verdict_text(item) is None, item


def test_coded_warnings_are_logged_in_the_plugins_words(fake_engine, pair, tmp_path):
    from fake_engine import CODED_WARNINGS

    fake_engine.mode("coded")
    moving, reference = pair
    fb = RecordingFeedback()
    res = _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif")}, fb)
    shown = ["only 7 independent tie points (12 or more recommended): the fit rests on little evidence",
             "no tie point in the north-east, south-west quadrant(s) of the overlap",
             'fake: a code the plugin does not know ("Tile size")',  # the engine's, in the dialog's names
             "fake: a message without a code of its own",
             "fake: coded, but without the data the wording needs"]
    assert [w for w in fb.warnings if w.startswith("ufm-coreg: ")] == ["ufm-coreg: " + s for s in shown]
    assert res["VERDICT"] == "aligned-with-warnings"
    assert res["VERDICT_WARNINGS"] == "; ".join(shown[:2] + [m for m, _ in CODED_WARNINGS[2:]])
    assert res["VERDICT_WARNING_CODES"] == ("limited_independent_gcps,empty_quadrants,fake_unknown_code,other,"
                                            "limited_independent_gcps")
    assert res["VERDICT_REASON_CODES"] == ""


def test_a_message_sent_during_the_run_is_not_repeated_in_any_words(fake_engine, pair, tmp_path):
    """The forced run's warning "only 8 independent GCPs" (limited_independent_gcps) went to the log as
    the engine sent it; the summary's worded copy is not added."""
    fake_engine.mode("forced")
    moving, reference = pair
    fb = RecordingFeedback()
    with pytest.raises(QgsProcessingException):
        _run({"MOVING": moving, "REFERENCE": reference, "OUTPUT": str(tmp_path / "a.tif"), "STRICT": True,
              "FORCE": True}, fb)
    assert "only 8 independent GCPs" in fb.warnings
    assert not [w for w in fb.warnings if "8 independent tie points" in w], fb.warnings


def test_codes_missing_or_shorter_than_the_messages_fall_back():
    from ufm_coreg_qgis.algorithm import CoregisterAlgorithm

    verdict = CoregisterAlgorithm._verdict({"verdict": {
        "status": "aligned-with-warnings", "warnings": ["first", "second"],
        "warning_codes": [{"code": "limited_independent_gcps", "n": 5}], "reasons": ["r"]}})
    assert verdict["warning_codes"] == ["limited_independent_gcps", "other"]
    assert verdict["warning_texts"] == ["only 5 independent tie points: the fit rests on little evidence", None]
    assert verdict["reason_codes"] == ["other"] and verdict["reason_texts"] == [None]
