"""Config validation, the packaged recipes, and the train/finetune commands."""
from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from ufm_coreg.errors import ConfigError
from ufm_coreg.train.config import from_dict, load_config

from _ufm_train_helpers import TINY_OVERRIDES


def test_unknown_keys_rejected():
    base = {"data": {"sources": [{"kind": "images", "paths": ["x"], "modality": "optical"}]}}
    from_dict(base)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({**base, "optim": {"lrate": 1}})
    with pytest.raises(ConfigError, match="unknown section"):
        from_dict({**base, "optimiser": {}})
    with pytest.raises(ConfigError, match="augment: unknown key"):
        from_dict({**base, "augment": {"mirrror_prob": 0.5}})
    with pytest.raises(ConfigError, match="stage"):
        from_dict({**base, "stage": 5})
    with pytest.raises(ConfigError, match="multiple of 8"):
        from_dict({"data": {**base["data"], "crop": 100}})


@pytest.mark.parametrize("name", ["stage1", "stage2", "stage3", "finetune_example", "smoke"])
def test_packaged_configs_validate(name):
    cfg = load_config(name)
    assert cfg.optim.betas == (0.9, 0.98)
    if name.startswith("stage"):
        assert cfg.schedule.name == name
        assert cfg.run.resume == f"runs/scene/{name}.resume.pt"
        assert cfg.run.max_minutes is not None


def test_packaged_recipes_never_use_validation_data(recipe_data):
    """Every source of the recipes builds, and none reads the validation split."""
    for _, data in recipe_data.values():
        for s in data.sources:
            for v in s.views:
                for r in (v.a, v.b):
                    p = str(getattr(r, "path", ""))
                    assert "35VPK" not in p  # the BigEarthNet validation patches
                    assert "sen1floods11" not in p  # the whole chip is a validation scene
                    if "/srif/" in p:
                        assert int(p.split("pair")[-1].split("_")[0]) <= 140
                        assert "Optical-SAR" not in p  # its truth does not describe its images
                    if "/landsat8/" in p:
                        assert r.region[2] <= 0.8 * r.full_shape[0]


def _write_cfg(tmp_path, synth_root, **extra):
    import yaml

    d = {
        "stage": 1,
        "model": {"preset": "tiny", "overrides": TINY_OVERRIDES},
        "data": {"root": str(synth_root), "crop": 64, "batch_size": 2,
                 "sources": [{"kind": "images", "paths": ["opt.png"], "modality": "optical"}]},
        "augment": {"min_matches": 4},
        "run": {"max_steps": 2, "threads": 1, "log_every": 1},
        "validation": {"sets": [], "at_start": False, "every_steps": 0},
        **extra,
    }
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def test_train_command(synth_root, tmp_path):
    from ufm_coreg.cli.main import cli

    cfg = _write_cfg(tmp_path, synth_root)
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["train", "--stage", "1", "--config", str(cfg), "--out", str(out), "--json",
                                 "--progress", "none"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output.strip().splitlines()[-1])
    assert summary["step"] == 2 and summary["reason"] == "max_steps"
    assert (out / "resume.pt").exists() and (out / "weights.pt").exists() and (out / "log.jsonl").exists()
    from ufm_coreg.model import sha256_file

    assert sha256_file(out / "weights.pt") == summary["sha256"]
    # resuming with a larger budget continues from step 2
    r = CliRunner().invoke(cli, ["train", "--config", str(cfg), "--out", str(out), "--max-steps", "3", "--json",
                                 "--progress", "none"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1])["step"] == 3
    # a stage that disagrees with the config is refused
    r = CliRunner().invoke(cli, ["train", "--stage", "2", "--config", str(cfg), "--out", str(out)])
    assert r.exit_code == 2 and "disagrees" in r.output


def test_train_command_bad_config(tmp_path):
    from ufm_coreg.cli.main import cli

    p = tmp_path / "bad.yaml"
    p.write_text("data: {sources: [{kind: images, paths: [x], modality: optical}]}\nrun: {max_stepz: 3}\n")
    r = CliRunner().invoke(cli, ["train", "--config", str(p)])
    assert r.exit_code == 2 and "unknown key" in r.output and "max_stepz" in r.output
    r = CliRunner().invoke(cli, ["train", "--config", str(tmp_path / "missing.yaml")])
    assert r.exit_code == 2 and "not found" in r.output


def test_finetune_command(synth_root, tmp_path):
    import cv2
    import numpy as np

    from ufm_coreg.cli.main import cli
    from ufm_coreg.model import UFM, UFMConfig, save_weights

    base = UFM(UFMConfig.preset("tiny", **TINY_OVERRIDES))
    save_weights(tmp_path / "base.pt", base)
    # a SRIF-style folder of optical/sar pairs with identity ground truth
    folder = tmp_path / "pairs"
    folder.mkdir()
    from _ufm_train_helpers import textured

    for i in range(1, 11):
        im = textured(10 + i, (96, 96))
        cv2.imwrite(str(folder / f"pair{i}_1.png"), im)
        cv2.imwrite(str(folder / f"pair{i}_2.png"), 255 - im)
        np.savetxt(folder / f"gt_{i}.txt", np.array([[1, 0, 0], [0, 1, 0]], float))
    cfg = _write_cfg(tmp_path, synth_root)
    out = tmp_path / "ft"
    r = CliRunner().invoke(cli, ["finetune", "--from", str(tmp_path / "base.pt"), "--modalities", "optical,sar",
                                 "--data", str(folder), "--fraction", "0.2", "--config", str(cfg),
                                 "--out", str(out), "--max-steps", "2", "--json", "--progress", "none"])
    assert r.exit_code == 0, r.output
    from ufm_coreg.model import load_weights

    m = load_weights(out / "weights.pt")
    meta = m.weights_meta
    assert meta["stage"] == "finetune" and meta["trained_pairs"] == ["optical-sar"]
    assert meta["config"]["data"]["fraction"] == 0.2
    # attention and generic FFN are bit-identical to the starting weights
    sd0, sd1 = base.state_dict(), m.state_dict()
    for k in sd0:
        if ".attn" in k or "ffn_generic" in k or k.startswith("backbone."):
            assert bool((sd0[k] == sd1[k]).all()), k
    r = CliRunner().invoke(cli, ["finetune", "--from", str(tmp_path / "base.pt"), "--modalities", "optical",
                                 "--data", str(folder)])
    assert r.exit_code == 2 and "two names" in r.output
