"""Weights contract: round trip, hash check, safe loading, registry, ``default`` without weights, CLI."""
from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

import ufm_coreg.model.weights as W  # noqa: E402
from ufm_coreg.errors import WeightsError  # noqa: E402
from ufm_coreg.model import UFM, UFMConfig, load_weights, save_weights  # noqa: E402


class Custom:
    def __init__(self):
        self.x = 1


@pytest.fixture(scope="module")
def trained_like():
    torch.manual_seed(0)
    m = UFM(UFMConfig.preset("tiny", modalities=("optical", "sar"))).eval()
    with torch.no_grad():  # non-trivial assistants and BN statistics, as after training
        for name, p in m.named_parameters():
            if ".fc2." in name:
                p.normal_(std=0.05)
        for name, b in m.named_buffers():
            if name.endswith("running_mean"):
                b.normal_(std=0.1)
    return m


@pytest.fixture()
def registry(tmp_path, monkeypatch):
    """A private weights folder + registry.json (the real one is never touched)."""
    monkeypatch.setattr(W, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(W, "REGISTRY_PATH", tmp_path / "registry.json")

    def write(data):
        (tmp_path / "registry.json").write_text(json.dumps(data))

    write({"default": None})
    return write


def test_round_trip_identical_outputs(tmp_path, trained_like):
    path = tmp_path / "w.pt"
    digest = save_weights(path, trained_like, meta={"steps": 3, "data": ["srif"]})
    assert digest == W.sha256_file(path) and len(digest) == 64
    loaded = load_weights(path, sha256=digest)
    assert not loaded.training
    assert loaded.cfg == trained_like.cfg and loaded.weights_meta == {"steps": 3, "data": ["srif"]}
    x0, x1 = torch.rand(1, 1, 48, 48), torch.rand(1, 1, 48, 48)
    a = trained_like.match(x0, x1, ("optical", "sar"), threshold=0.0)
    b = loaded.match(x0, x1, ("optical", "sar"), threshold=0.0)
    assert len(a["b_ids"]) > 0
    for k in ("kpts0", "kpts1", "conf", "sigma2"):
        assert torch.equal(a[k], b[k]), k
    payload = torch.load(path, weights_only=True)
    assert payload["format_version"] == W.FORMAT_VERSION
    assert payload["modalities"] == ["optical", "sar"] and payload["pairs"] == ["optical-sar"]
    assert payload["normalisation"]["sar"]["log_if_linear"] is True
    assert set(payload) == {"format_version", "config", "modalities", "pairs", "normalisation", "state_dict", "meta"}


def test_added_modality_survives_round_trip(tmp_path):
    m = UFM(UFMConfig.preset("tiny", modalities=("optical", "sar"))).eval()
    m.add_modality("nir")
    save_weights(tmp_path / "w.pt", m)
    loaded = load_weights(tmp_path / "w.pt")
    assert loaded.modalities == ["optical", "sar", "nir"]
    assert loaded.pairs == ["optical-sar", "optical-nir", "sar-nir"]


def test_hash_mismatch_refused(tmp_path, trained_like):
    path = tmp_path / "w.pt"
    save_weights(path, trained_like)
    with pytest.raises(WeightsError, match="SHA-256"):
        load_weights(path, sha256="0" * 64)


def test_pickled_custom_object_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format_version": 1, "config": {}, "payload": Custom()}, path)
    with pytest.raises(WeightsError, match="not a safe"):
        load_weights(path)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(WeightsError):
        load_weights(junk)
    plain = tmp_path / "plain.pt"
    torch.save({"weight": torch.zeros(2)}, plain)
    with pytest.raises(WeightsError, match="lacks"):
        load_weights(plain)


def test_tensor_shape_mismatch_refused(tmp_path, trained_like):
    path = tmp_path / "w.pt"
    save_weights(path, trained_like)
    payload = torch.load(path, weights_only=True)
    payload["config"]["d_model"] = 32  # the config no longer describes the tensors
    torch.save(payload, path)
    with pytest.raises(WeightsError, match="do not fit"):
        load_weights(path)


def test_default_without_weights_is_an_error(registry):
    with pytest.raises(WeightsError) as e:
        load_weights("default")
    msg = str(e.value)
    assert "ufm-coreg train" in msg and "--weights" in msg and "\n" not in msg
    from ufm_coreg import Matcher

    with pytest.raises(WeightsError):
        Matcher.from_pretrained()
    from ufm_coreg.matching.registry import resolve_auto_matcher

    name, reason = resolve_auto_matcher()
    assert name == "classical" and "no trained UFM default weights" in reason
    for pair in (("sar", "optical"), ("optical", "thermal"), ("depth", "optical"), ("sar", "nir")):
        name, reason = resolve_auto_matcher(pair)
        assert name == "structural" and f"cross-modal pair ({pair[0]}-{pair[1]})" in reason, pair
    for pair in (("optical", "optical"), ("nir", "optical"), ("swir", "nir"), ("sar", "sar")):
        assert resolve_auto_matcher(pair)[0] == "classical", pair
    with pytest.raises(WeightsError, match="neither a file nor a registered name"):
        load_weights("no-such-name")


def test_registered_name_with_hash(registry, tmp_path, trained_like):
    digest = save_weights(tmp_path / "tiny.pt", trained_like)
    registry({"default": {"file": "tiny.pt", "sha256": digest, "preset": "tiny"}, "bad": {"file": "tiny.pt", "sha256": "1" * 64}})
    m = load_weights("default")
    assert m.cfg == trained_like.cfg
    with pytest.raises(WeightsError, match="SHA-256"):
        load_weights("bad")
    from ufm_coreg.matching.registry import get_matcher, resolve_auto_matcher

    assert resolve_auto_matcher()[0] == "ufm"
    name, reason = resolve_auto_matcher(("sar", "optical"))
    assert name == "ufm" and "cross-modal pair (sar-optical)" in reason
    name, reason = resolve_auto_matcher(("optical", "optical"))
    assert name == "classical" and "same-modality pair" in reason and "--matcher ufm" in reason
    name, reason = resolve_auto_matcher(("nir", "optical"))
    assert name == "classical" and "reflective optical bands (nir-optical)" in reason
    assert resolve_auto_matcher(("swir", "nir"))[0] == "classical"
    for pair in (("optical", "sar"), ("sar", "nir"), ("map", "optical"), ("depth", "optical"), ("night", "optical"),
                 ("thermal", "optical"), ("optical", "infrared"), ("sar", "thermal")):
        name, reason = resolve_auto_matcher(pair)
        assert name == "ufm" and f"cross-modal pair ({pair[0]}-{pair[1]})" in reason, pair
    matcher = get_matcher("auto", device="cpu")
    assert matcher.name == "ufm"
    # CLI: list shows the entries, hash prints the digest and a summary
    from ufm_coreg.cli.weights import weights

    r = CliRunner().invoke(weights, ["list"])
    assert r.exit_code == 0 and "default" in r.output and digest in r.output and "installed" in r.output
    r = CliRunner().invoke(weights, ["hash", str(tmp_path / "tiny.pt")])
    assert r.exit_code == 0 and digest in r.output and "modalities optical, sar" in r.output


def test_cli_hash_of_a_non_weights_file(tmp_path):
    from ufm_coreg.cli.weights import weights

    p = tmp_path / "x.bin"
    p.write_bytes(b"abc")
    r = CliRunner().invoke(weights, ["hash", str(p)])
    assert r.exit_code == 2
    assert "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad" in r.output


def test_get_matcher_names():
    from ufm_coreg.errors import ConfigError
    from ufm_coreg.matching.registry import get_matcher

    assert get_matcher("classical").name == "classical"
    assert get_matcher("sift", max_shift=5.0).name == "sift"
    with pytest.raises(ConfigError, match="unknown matcher"):
        get_matcher("superglue")


def test_evaluation_builds_ufm_with_and_without_guided_rematching():
    """``ufm`` (the product's matcher) re-matches around the network's model; ``ufm-net`` keeps the
    network's own (template-refined) matches, so the evaluation can show both in one run."""
    from ufm_coreg.errors import ConfigError
    from ufm_coreg.eval.matchers import build_matcher

    full, net = build_matcher("ufm", device="cpu"), build_matcher("ufm-net", device="cpu")
    assert full.preset.guided is True and net.preset.guided is False
    assert full.preset.refine == net.preset.refine == "structure"
    with pytest.raises(ConfigError, match="ufm-net"):
        build_matcher("ufm-fast")


def test_register_weights(registry, tmp_path, trained_like):
    from ufm_coreg.cli.weights import weights

    digest = save_weights(tmp_path / "ufm-tiny-default.pt", trained_like, meta={"stage": "stage3", "steps": 7})
    r = CliRunner().invoke(weights, ["register", str(tmp_path / "ufm-tiny-default.pt")])
    assert r.exit_code == 0, r.output
    assert f"sha256={digest}" in r.output
    entry = json.loads((tmp_path / "registry.json").read_text())["default"]
    assert entry["file"] == "ufm-tiny-default.pt" and entry["sha256"] == digest and entry["steps"] == 7
    assert W.default_weights_available() and load_weights("default").cfg == trained_like.cfg
    # outside the package folder, too large, or not a weights file: refused with one line, registry unchanged
    other = tmp_path / "elsewhere"
    other.mkdir()
    save_weights(other / "w.pt", trained_like)
    r = CliRunner().invoke(weights, ["register", str(other / "w.pt"), "--name", "x"])
    assert r.exit_code == 2 and "not in the package's weights folder" in r.output and "\n" == r.output[-1]
    with pytest.raises(WeightsError, match="over the 0.001 MB"):
        W.register_weights(tmp_path / "ufm-tiny-default.pt", "y", max_mb=0.001)
    (tmp_path / "junk.pt").write_bytes(b"abc")
    with pytest.raises(WeightsError):
        W.register_weights(tmp_path / "junk.pt", "z")
    assert set(json.loads((tmp_path / "registry.json").read_text())) == {"default"}


def test_shipped_default_weights_are_registered_small_and_load_offline():
    """The package ships its default weights: registered with the file's SHA-256, at most 15 MB,
    the structure-input tiny model, and ``Matcher.from_pretrained()`` loads them (hash checked)."""
    reg = json.loads(W.REGISTRY_PATH.read_text())
    entry = reg["default"]
    path = W.WEIGHTS_DIR / entry["file"]
    assert path.is_file() and path.stat().st_size <= 15 * 2**20
    assert W.sha256_file(path) == entry["sha256"]
    from ufm_coreg import Matcher

    m = Matcher.from_pretrained(device="cpu")
    assert m.model.cfg.input_features == "structure" and m.preset.refine == "structure"
    assert {"optical", "sar", "nir", "swir", "thermal"} <= set(m.model.modalities)
