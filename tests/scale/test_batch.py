"""Many pairs at once: ``coregister_many`` and ``ufm-coreg batch`` (one reference or a time series,
one report per raster, a CSV + markdown summary, failures recorded, the same executor for all)."""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from ufm_coreg.batch import CSV_COLUMNS, coregister_many
from ufm_coreg.errors import CancelledError, ConfigError, InputError, OutputError

RUN = dict(matcher="classical", tile_size=128)


@pytest.fixture(scope="module")
def pair2(tmp_path_factory):
    """A second moving raster of the same scene (same reference texture), another shift."""
    from ufm_coreg.demo import make_demo_pair

    return make_demo_pair(tmp_path_factory.mktemp("scale_pair2"), size=384, shift=(-2.1, 1.4), rotation_deg=0.0)


def _files(folder):
    """The rasters, reports and summaries in ``folder`` (not the optional side outputs: GCP exports,
    tile maps, whose defaults belong to the single-run engine)."""
    return sorted(n for n in os.listdir(folder) if n.endswith((".tif", ".report.json", ".csv", ".md")))


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_many_rasters_onto_one_reference_with_a_failure(pair, pair2, tmp_path):
    bad = tmp_path / "bad.tif"
    bad.write_text("not a raster")
    out = tmp_path / "out"
    res = coregister_many([pair.moving, str(bad), pair2.moving], reference=pair.reference, out_dir=out, **RUN)
    assert [i.status for i in res.items] == ["aligned", "failed", "aligned"]
    assert res.exit_code == 1 and res.failed[0].file == str(bad) and res.failed[0].exit_code == 2
    assert "not a raster" in res.failed[0].error or "bad.tif" in res.failed[0].error
    # one output + report per aligned raster; the second "moving.tif" does not overwrite the first
    assert _files(out) == ["moving_2_aligned.report.json", "moving_2_aligned.tif",
                           "moving_aligned.report.json", "moving_aligned.tif", "summary.csv", "summary.md"]
    for item, truth in ((res.items[0], pair), (res.items[2], pair2)):
        q = np.array([[50.0, 60.0], [300.0, 330.0]])
        assert np.abs(item.result.transform(q) - truth.true_T(q)).max() < 0.2
        assert item.n_gcps == len(item.result.gcps) > 10 and item.seconds > 0
        assert json.load(open(item.report))["status"] == "aligned"
    # the CSV: the documented columns, one row per raster, numbers equal to the results
    rows = _read_csv(out / "summary.csv")
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 4
    col = {name: i for i, name in enumerate(CSV_COLUMNS)}
    first = rows[1]
    assert first[col["file"]] == pair.moving and first[col["status"]] == "aligned"
    assert float(first[col["rmse_px"]]) == pytest.approx(res.items[0].rmse_px, abs=1e-4)
    assert float(first[col["shift_x_px"]]) == pytest.approx(res.items[0].shift_px[0], abs=1e-4)
    assert int(first[col["n_gcps"]]) == res.items[0].n_gcps and first[col["transform"]] == res.items[0].transform
    assert rows[2][col["status"]] == "failed" and rows[2][col["error"]] == res.items[1].error
    assert rows[2][col["output"]] == ""
    md = (out / "summary.md").read_text()
    assert "| file | status | verdict | transform | GCPs | RMSE px | shift px (x, y) | seconds |" in md
    assert "2 aligned, 1 failed, 3 rows." in md and "## Failures" in md and "`bad.tif`" in md
    # a second run into the same folder refuses before doing anything, unless --overwrite
    with pytest.raises(OutputError, match="summary.csv already exists; use --overwrite"):
        coregister_many([pair.moving], reference=pair.reference, out_dir=out, **RUN)
    again = coregister_many([pair.moving], reference=pair.reference, out_dir=out, overwrite=True, **RUN)
    assert again.exit_code == 0 and len(_read_csv(out / "summary.csv")) == 2


def test_a_time_series_is_aligned_onto_its_first_image(pair, pair2, tmp_path):
    res = coregister_many([pair.reference, pair.moving, pair2.moving], time_series=True, out_dir=tmp_path, **RUN)
    assert res.reference == pair.reference
    assert [i.status for i in res.items] == ["reference", "aligned", "aligned"] and res.exit_code == 0
    rows = _read_csv(tmp_path / "summary.csv")
    assert [r[1] for r in rows[1:]] == ["reference", "aligned", "aligned"]
    with pytest.raises(ConfigError, match="no reference with time_series"):
        coregister_many([pair.moving, pair2.moving], reference=pair.reference, time_series=True, out_dir=tmp_path)
    with pytest.raises(ConfigError, match="at least two images"):
        coregister_many([pair.moving], time_series=True, out_dir=tmp_path)
    with pytest.raises(ConfigError, match="give the reference raster"):
        coregister_many([pair.moving], out_dir=tmp_path)
    with pytest.raises(ConfigError, match="unknown configuration key 'tile_sise'"):
        coregister_many([pair.moving], reference=pair.reference, out_dir=tmp_path / "x", tile_sise=3)


def test_an_unreadable_reference_stops_the_batch_at_once(pair, tmp_path):
    with pytest.raises(InputError) as info:
        coregister_many([pair.moving], reference=str(tmp_path / "missing.tif"), out_dir=tmp_path / "o", **RUN)
    assert info.value.exit_code == 2
    assert os.listdir(tmp_path / "o") == []


def test_cancelling_keeps_the_finished_rasters_and_a_true_summary(pair, pair2, tmp_path):
    class CancelAfterFirst:
        def __init__(self):
            self.done = False

        def progress(self, fraction, message=None):
            if fraction >= 0.5:  # the first of two rasters is finished
                self.done = True

        def info(self, message):
            pass

        def warning(self, message):
            pass

        def is_cancelled(self):
            return self.done

    with pytest.raises(CancelledError):
        coregister_many([pair.moving, pair2.moving], reference=pair.reference, out_dir=tmp_path,
                        progress=CancelAfterFirst(), **RUN)
    rows = _read_csv(tmp_path / "summary.csv")
    assert [r[1] for r in rows[1:]] == ["aligned"]
    assert _files(tmp_path) == ["moving_aligned.report.json", "moving_aligned.tif", "summary.csv",
                                "summary.md"]


def test_batch_on_the_same_dask_cluster_equals_in_process(pair, pair2, dask_client, tmp_path):
    local = coregister_many([pair.moving, pair2.moving], reference=pair.reference, out_dir=tmp_path / "a", **RUN)
    dist = coregister_many([pair.moving, pair2.moving], reference=pair.reference, out_dir=tmp_path / "b",
                           executor=dask_client, **RUN)
    assert dask_client.status == "running"  # the caller's client is not closed
    for a, b in zip(local.items, dist.items):
        np.testing.assert_array_equal(a.result.gcps.mov_xy, b.result.gcps.mov_xy)
        assert a.result.transform.to_dict() == b.result.transform.to_dict()
        assert b.result.report["matcher"]["executor"] == "dask"


def test_cli_batch_time_series_on_a_running_dask_scheduler(pair, pair2, dask_cluster, tmp_path):
    from click.testing import CliRunner

    from ufm_coreg.cli.main import cli

    cluster, _ = dask_cluster
    out = tmp_path / "ts"
    r = CliRunner().invoke(cli, ["batch", "--time-series", pair.reference, pair.moving, pair2.moving, "-d", str(out),
                                 "--matcher", "classical", "--tile-size", "128", "--dask-scheduler",
                                 cluster.scheduler_address, "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    assert [row["status"] for row in rows] == ["reference", "aligned", "aligned"]
    report = json.load(open(rows[1]["report"]))
    assert report["matcher"]["executor"] == "dask"
    # human output, a failure -> exit code 1 and the summary still written
    bad = tmp_path / "bad.tif"
    bad.write_text("not a raster")
    r = CliRunner().invoke(cli, ["batch", pair.reference, pair.moving, str(bad), "-d", str(tmp_path / "h"),
                                 "--matcher", "classical", "--tile-size", "128"])
    assert r.exit_code == 1
    assert "FAILED    " + str(bad) in r.stdout and "1 of 2 rasters could not be aligned" in r.stderr
    assert (tmp_path / "h" / "summary.md").exists()
    # an unknown executor combination is a usage error
    r = CliRunner().invoke(cli, ["batch", pair.reference, pair.moving, "-d", str(tmp_path / "u"),
                                 "--executor", "pool", "--dask-scheduler", "tcp://127.0.0.1:9"])
    assert r.exit_code == 2 and "needs the dask executor" in r.stderr


def test_verdicts_decide_the_rows_and_the_exit_code(pair, tmp_path, monkeypatch):
    """aligned-with-warnings counts as aligned; a refusal (raised, or forced and written) as a failure."""
    import ufm_coreg.api as api
    from ufm_coreg.errors import RefusedError

    class Fake:
        def __init__(self, status):
            self.status = status

        def summary(self):
            return {"status": self.status, "output": "o.tif", "report": "o.report.json", "transform": "shift",
                    "n_gcps": 9, "rmse_px": 0.5, "shift_px": [1.0, -2.0], "verdict": {"status": self.status}}

    outcomes = iter(["aligned-with-warnings", "raise", "refused"])

    def fake_coregister(moving, reference, output=None, **kw):
        what = next(outcomes)
        if what == "raise":
            exc = RefusedError("refused: the held-out RMSE is 7.1 px (maximum 2.0 px)")
            exc.result = Fake("refused")
            raise exc
        return Fake(what)

    monkeypatch.setattr(api, "coregister", fake_coregister)
    res = coregister_many(["a.tif", "b.tif", "c.tif"], reference=pair.reference, out_dir=tmp_path)
    assert [(i.status, i.verdict) for i in res.items] == [("aligned-with-warnings", "aligned-with-warnings"),
                                                          ("failed", "refused"), ("refused", "refused")]
    assert res.items[1].exit_code == 1 and "held-out RMSE" in res.items[1].error
    assert [i.file for i in res.failed] == ["b.tif", "c.tif"] and res.exit_code == 1
    assert "1 aligned, 2 failed, 3 rows." in (tmp_path / "summary.md").read_text()
