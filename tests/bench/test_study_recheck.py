"""The recheck study's rules (benchmarks/study_recheck.py): a pair the images confirm keeps its
first set under the gated rules; otherwise the best-supported allowed candidate, ties to the
earlier; the table scores each rule's picks and counts the pairs it searched further."""
from __future__ import annotations

import pytest
from _bench import load_benchmark


@pytest.fixture(scope="module")
def study():
    return load_benchmark("study_recheck")


def _row(confirmed, seed=0, **support_error):
    return {"seed": seed, "check": {"windows": 12, "residual_px": 1.0 if confirmed else 6.0, "confirmed": confirmed},
            "candidates": {n: {"support": s, "error": e} for n, (s, e) in support_error.items()}}


ROW = dict(network=(100, 30.0), network__224=(120, 2.0), network__512=(150, 4.0), structural=(160, 40.0))


def _cands(**kw):
    return {k.replace("__", "@"): v for k, v in kw.items()}


def test_gated_rules_keep_a_confirmed_first_set(study):
    rules = study.rules()
    confirmed, doubted = _row(True, **_cands(**ROW)), _row(False, **_cands(**ROW))
    assert study.pick(confirmed, *rules["recheck (shipped)"]) == "network"
    assert study.pick(doubted, *rules["recheck (shipped)"]) == "structural"
    assert study.pick(doubted, *rules["recheck, no structural"]) == "network@512"
    assert study.pick(doubted, *rules["recheck, shipped sides only"]) == "network@224"
    assert study.pick(confirmed, *rules["always"]) == "structural"
    assert study.pick(doubted, *rules["first set only"]) == "network"
    tie = _row(False, **_cands(network=(100, 1.0), network__224=(100, 9.0)))
    assert study.pick(tie, *rules["always"]) == "network"


def test_table_scores_the_picks_and_counts_the_searches(study):
    rows = [_row(True, 0, **_cands(**ROW)), _row(False, 1, **_cands(**ROW))]
    out = study.table(rows).splitlines()
    shipped = next(line for line in out if line.startswith("| recheck (shipped) |"))
    first = next(line for line in out if line.startswith("| first set only |"))
    # shipped: seed 0 keeps the first set (30 px: a failure), seed 1 takes the structural (40 px)
    assert "| 1 of 2 |" in shipped and ", 0 %" in shipped
    assert "| 0 of 2 |" in first
    nostruct = next(line for line in out if line.startswith("| recheck, no structural |"))
    assert nostruct.count(", 100 %") == 1 and nostruct.count(", 50 %") == 1  # seed 1 and pooled
