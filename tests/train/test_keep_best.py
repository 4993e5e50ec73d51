"""validation.keep_best (early stopping): the export is the weights of the best validation, kept across
a resume; a metric that validation does not produce is a one-line config error."""
from __future__ import annotations

import json

import pytest
import torch

from ufm_coreg.errors import ConfigError
from ufm_coreg.model.weights import load_weights, sha256_file
from ufm_coreg.train.trainer import Trainer

from _ufm_train_helpers import make_cfg


def _cfg(root, metric="auc@10", max_steps=6):
    return make_cfg(root, "stage1", validation={"sets": [], "at_start": True, "every_steps": 2, "keep_best": metric},
                    run={"max_steps": max_steps, "export": str(root / "best.pt"), "resume": str(root / "r.pt")})


def _scripted(tr, values):
    """Replace the validator: the i-th validation returns auc@10 = values[i]; remembers the weights seen."""
    seen = []

    def validate():
        v = values[len(seen)]
        seen.append({k: t.detach().clone() for k, t in tr.model.state_dict().items()})
        res = {"auc@10": float(v), "n_pairs": 1}
        tr.last_val, tr.last_val_step = res, tr.step
        return res

    tr.validate = validate
    return seen


def test_export_is_the_best_validation(synth_root):
    tr = Trainer(_cfg(synth_root), resume=False)
    seen = _scripted(tr, [5.0, 9.0, 3.0, 4.0])  # steps 0, 2, 4, 6
    summary = tr.fit()
    assert len(seen) == 4
    assert summary["best"]["step"] == 2 and summary["best"]["value"] == 9.0
    assert summary["sha256"] == sha256_file(synth_root / "best.pt")
    model = load_weights(synth_root / "best.pt")
    assert model.weights_meta["steps"] == 2
    best = seen[1]
    for k, t in model.state_dict().items():
        assert torch.equal(t, best[k]), k
    # the last step's weights differ from the kept ones (training moved on)
    assert any(not torch.equal(t, seen[3][k]) for k, t in model.state_dict().items() if t.is_floating_point())
    events = [json.loads(l) for l in (synth_root / "run" / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in events if e["event"] == "best"] == [0, 2]
    assert [e for e in events if e["event"] == "export"][0]["kept_best"] is True


def test_best_survives_resume(synth_root):
    tr = Trainer(_cfg(synth_root, max_steps=2), resume=False)
    _scripted(tr, [5.0, 9.0])
    tr.fit(export=False)
    tr2 = Trainer(_cfg(synth_root, max_steps=6), resume=True)
    assert tr2.best["value"] == 9.0 and tr2.best["step"] == 2
    _scripted(tr2, [7.0, 8.0])  # steps 4, 6: never better than the 9.0 of step 2
    summary = tr2.fit()
    assert summary["best"]["step"] == 2
    assert load_weights(synth_root / "best.pt").weights_meta["steps"] == 2


def test_unknown_metric_is_a_config_error(synth_root):
    tr = Trainer(_cfg(synth_root, metric="auc@11"), resume=False)
    _scripted(tr, [5.0])
    with pytest.raises(ConfigError, match="keep_best 'auc@11' is not a validation metric; use one of auc@10"):
        tr.fit()
