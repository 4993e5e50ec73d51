"""benchmarks/bench_tile_max_side.py runs end to end on one small tile and reports each setting; the
engine's setting (network at 384 px, guided step 64) recovers the known shift of the synthetic SAR
tile to about a pixel."""
from __future__ import annotations

import json

import pytest
from _bench import load_benchmark

pytest.importorskip("torch")


def test_one_tile_each_setting(tmp_path):
    from ufm_coreg.model.weights import default_weights_available

    if not default_weights_available():
        pytest.skip("no default UFM weights installed")
    bench = load_benchmark("bench_tile_max_side")
    out = tmp_path / "rows.json"
    assert bench.main(["--size", "560", "--tiles", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["setting"] for r in rows] == [s for s, _ in bench.SETTINGS]
    for r in rows:
        assert r["seconds"] > 0 and r["n_matches"] >= 6, r
    engine = next(r for r in rows if "engine default" in r["setting"])
    assert engine["options"] == {"max_side": 384, "guided_step": 64, "verify_px": None, "structural_hypothesis": None,
                                 "scale_hypothesis": None, "recheck": None, "fine_template": None,
                                 "crop_to_valid": False, "guided_settle": None, "box_search": False}
    assert engine["median_error_px"] < 1.5, engine
