"""UFM network: forward contract shapes, assistant routing (hooks), layer equations, ablations."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from ufm_coreg.errors import ConfigError, ModalityError  # noqa: E402
from ufm_coreg.model import UFM, UFMConfig  # noqa: E402
from ufm_coreg.model.mia import MIALayer  # noqa: E402


def small_cfg(**kw):
    base = dict(modalities=("optical", "sar", "nir"), n_layers=4, n_pair_layers=2)
    base.update(kw)
    return UFMConfig.preset("tiny", **base)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return UFM(small_cfg()).eval()


def test_forward_shapes(model):
    b = 2
    img0 = torch.rand(b, 1, 64, 64)
    img1 = torch.rand(b, 1, 48, 80)
    feats = model.extract(img0, img1, ("optical", "sar"))
    c, cf = model.cfg.d_model, model.cfg.fine_dim
    assert feats["feat_c0"].shape == (b, 64, c)
    assert feats["feat_c1"].shape == (b, 6 * 10, c)
    assert feats["feat_f0"].shape == (b, cf, 32, 32)
    assert feats["feat_f1"].shape == (b, cf, 24, 40)
    assert feats["hw0_c"] == (8, 8) and feats["hw1_c"] == (6, 10)
    assert feats["hw0_f"] == (32, 32) and feats["hw1_f"] == (24, 40)
    conf = model.coarse_confidence(feats)
    assert conf.shape == (b, 64, 60)
    assert torch.all(conf >= 0) and torch.all(conf <= 1)
    # each row/column of a dual softmax sums to at most 1
    conf = conf.detach()
    assert float(conf.sum(2).max()) <= 1 + 1e-5 and float(conf.sum(1).max()) <= 1 + 1e-5
    b_ids = torch.tensor([0, 1, 1])
    i_ids = torch.tensor([0, 9, 63])
    j_ids = torch.tensor([5, 0, 59])
    fine = model.fine_predict(feats, b_ids, i_ids, j_ids)
    assert fine["kpts0"].shape == (3, 2) and fine["kpts1"].shape == (3, 2) and fine["sigma2"].shape == (3,)
    # kpts0 = centre of cell i: token 9 of an 8-wide grid is row 1, col 1 -> (11.5, 11.5)
    assert fine["kpts0"][1].tolist() == [11.5, 11.5]
    # kpts1 within the +-5 px window around the centre of cell j (token 59 of 10-wide grid: r5 c9)
    centre = torch.tensor([8 * 9 + 3.5, 8 * 5 + 3.5])
    assert torch.all((fine["kpts1"][2] - centre).abs() <= 5.0 + 1e-5)
    assert torch.all(fine["sigma2"] > 0)
    out = model.match(img0, img1, ("optical", "sar"), threshold=0.0)
    n = len(out["b_ids"])
    assert n > 0
    for k in ("kpts0", "kpts1"):
        assert out[k].shape == (n, 2)
    assert out["conf"].shape == (n,) and out["sigma2"].shape == (n,)


def test_fine_outputs_are_differentiable(model):
    model.train()
    try:
        img0 = torch.rand(1, 1, 32, 32)
        img1 = torch.rand(1, 1, 32, 32)
        feats = model.extract(img0, img1, ("sar", "nir"))
        conf = model.coarse_confidence(feats)
        fine = model.fine_predict(feats, torch.tensor([0, 0]), torch.tensor([5, 6]), torch.tensor([5, 9]))
        loss = -torch.log(conf[0, 5, 5] + 1e-6) + fine["kpts1"].sum() + fine["sigma2"].sum()
        loss.backward()
        grads = {n: p.grad for n, p in model.named_parameters()}
        assert grads["backbone.stem.0.weight"] is not None
        assert grads["coarse_mia.layers.0.attn.q.weight"] is not None
        assert grads["fine_mia.layers.1.pair_assistants.sar__nir.fc2.weight"] is not None
        assert grads["fine_merge.weight"] is not None
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_empty_fine_and_masks(model):
    img = torch.rand(1, 1, 32, 32)
    mask = torch.ones(1, 4, 4, dtype=torch.bool)
    mask[0, :, 2:] = False
    with torch.no_grad():
        feats = model.extract(img, img, ("optical", "optical"), mask, mask)
        conf = model.coarse_confidence(feats)
    invalid = ~mask.view(1, -1)
    assert float(conf[0][invalid[0]].abs().max()) == 0.0
    assert float(conf[0][:, invalid[0]].abs().max()) == 0.0
    e = torch.zeros(0, dtype=torch.long)
    fine = model.fine_predict(feats, e, e, e)
    assert fine["kpts1"].shape == (0, 2) and fine["sigma2"].shape == (0,)
    out = model.match(img, img, ("optical", "optical"), mask, mask, threshold=0.0)
    cols = torch.div(out["kpts0"][:, 0], 8, rounding_mode="floor")
    assert torch.all(cols < 2)  # no match on the invalid right half


def _record_calls(mia, names=("assistants", "pair_assistants", "ffn_generic")):
    calls, handles = [], []
    for li, layer in enumerate(mia.layers):
        for group in names:
            mods = getattr(layer, group)
            items = mods.items() if group != "ffn_generic" else [("", mods)]
            for key, mod in items:
                def hook(m, inp, out, li=li, group=group, key=key):
                    calls.append((li, group, key, inp[0].detach().clone()))
                handles.append(mod.register_forward_hook(hook))
        def nhook(m, inp, out, li=li):
            calls.append((li, "norm2", "", out.detach().clone()))
        handles.append(layer.norm2.register_forward_hook(nhook))
    return calls, handles


def test_routing_cross_modal_pair(model):
    calls, handles = _record_calls(model.coarse_mia)
    try:
        model.extract(torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32), ("optical", "sar"))
    finally:
        for h in handles:
            h.remove()
    per_layer = {}
    for li, group, key, x in calls:
        per_layer.setdefault(li, []).append((group, key, x))
    assert sorted(per_layer) == [0, 1, 2, 3]
    for li in (0, 1):
        seq = [(g, k) for g, k, _ in per_layer[li] if g != "ffn_generic"]
        assert seq == [("norm2", ""), ("assistants", "optical"), ("norm2", ""), ("assistants", "sar")]
        ln = [x for g, _, x in per_layer[li] if g == "norm2"]
        xs = {k: x for g, k, x in per_layer[li] if g == "assistants"}
        # image0 tokens (first LN2 output) go to the optical assistant, image1 tokens to the sar one
        assert torch.equal(xs["optical"], ln[0]) and torch.equal(xs["sar"], ln[1])
    for li in (2, 3):
        seq = [(g, k) for g, k, _ in per_layer[li] if g not in ("ffn_generic", "norm2")]
        assert seq == [("pair_assistants", "optical__sar"), ("pair_assistants", "optical__sar")]
        ln = [x for g, _, x in per_layer[li] if g == "norm2"]
        xs = [x for g, _, x in per_layer[li] if g == "pair_assistants"]
        assert torch.equal(xs[0], ln[0]) and torch.equal(xs[1], ln[1])
    # the order given does not matter for the pair assistant key (canonical pair order)
    calls2, handles = _record_calls(model.coarse_mia, ("pair_assistants",))
    try:
        model.extract(torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32), ("sar", "optical"))
    finally:
        for h in handles:
            h.remove()
    assert {k for _, g, k, _ in calls2 if g == "pair_assistants"} == {"optical__sar"}


def test_routing_same_modal_pair_and_fine(model):
    calls, handles = _record_calls(model.coarse_mia, ("assistants", "pair_assistants"))
    fcalls, fhandles = _record_calls(model.fine_mia, ("assistants", "pair_assistants"))
    try:
        img = torch.rand(1, 1, 32, 32)
        feats = model.extract(img, img, ("optical", "optical"))
        model.fine_predict(feats, torch.tensor([0]), torch.tensor([3]), torch.tensor([3]))
    finally:
        for h in handles + fhandles:
            h.remove()
    got = [(li, g, k) for li, g, k, _ in calls if g != "norm2"]
    assert got == [(li, "assistants", "optical") for li in range(4) for _ in range(2)]
    fgot = [(li, g, k) for li, g, k, _ in fcalls if g != "norm2"]
    n_fine = model.cfg.fine_layers
    assert fgot == [(li, "assistants", "optical") for li in range(n_fine) for _ in range(2)]


def test_mixed_batch_routes_each_item(model):
    calls, handles = _record_calls(model.coarse_mia, ("assistants", "pair_assistants"))
    try:
        x = torch.rand(2, 1, 32, 32)
        model.extract(x, x, [("optical", "optical"), ("nir", "sar")])
    finally:
        for h in handles:
            h.remove()
    l0 = [(k, x.shape[0]) for li, g, k, x in calls if li == 0 and g == "assistants"]
    assert sorted(l0) == [("nir", 1), ("optical", 1), ("optical", 1), ("sar", 1)]
    l3 = sorted((g, k, x.shape[0]) for li, g, k, x in calls if li == 3 and g != "norm2")
    assert l3 == [("assistants", "optical", 1), ("assistants", "optical", 1),
                  ("pair_assistants", "sar__nir", 1), ("pair_assistants", "sar__nir", 1)]


@pytest.mark.parametrize("switch, group", [("use_generic_ffn", "ffn_generic"), ("use_assistant_ffn", "assistants")])
def test_ablation_switches_skip_the_ffn(switch, group):
    torch.manual_seed(0)
    m = UFM(small_cfg(**{switch: False})).eval()
    calls, handles = _record_calls(m.coarse_mia, ("ffn_generic", "assistants", "pair_assistants"))
    fcalls, fh = _record_calls(m.fine_mia, ("ffn_generic", "assistants", "pair_assistants"))
    try:
        out = m.match(torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32), ("optical", "sar"), threshold=0.0)
    finally:
        for h in handles + fh:
            h.remove()
    groups = {g for _, g, _, _ in calls + fcalls if g != "norm2"}
    skipped = {group, "pair_assistants"} if group == "assistants" else {group}
    assert groups.isdisjoint(skipped)
    assert groups  # the other FFN still runs
    assert len(out["b_ids"]) > 0


class _Mul(torch.nn.Module):
    def __init__(self, k):
        super().__init__()
        self.k = k

    def forward(self, x, *rest):
        return self.k * x


class _Add(torch.nn.Module):
    def __init__(self, k):
        super().__init__()
        self.k = k

    def forward(self, x):
        return x + self.k


class _FakeMSCA(torch.nn.Module):
    """'Attention' with a known map: a0 = 2 z0 + 0.5 mean(z1), a1 = 2 z1 + 0.5 mean(z0)."""

    def forward(self, z0, z1, mask0=None, mask1=None):
        return (2 * z0 + 0.5 * z1.mean(dim=1, keepdim=True).expand_as(z0),
                2 * z1 + 0.5 * z0.mean(dim=1, keepdim=True).expand_as(z1))


def test_layer_equations_ln_and_residuals():
    """V' = MSCA(LN1(V)) + V and V_out = (G + A)(LN2(V')) + V', checked with known maps."""
    layer = MIALayer(4, 2, 8, 8, "linear", ["optical", "sar"], ["optical-sar"], pair_layer=True)
    layer.norm1 = _Mul(3.0)
    layer.norm2 = _Add(1.0)
    layer.attn = _FakeMSCA()
    layer.ffn_generic = _Mul(5.0)
    layer.assistants["optical"] = _Mul(7.0)
    layer.assistants["sar"] = _Mul(11.0)
    torch.manual_seed(1)
    x0 = torch.randn(1, 3, 4)
    x1 = torch.randn(1, 5, 4)
    out0, out1 = layer(x0, x1, [("assistants", "optical", None)], [("assistants", "sar", None)])
    z0, z1 = 3 * x0, 3 * x1
    v0 = 2 * z0 + 0.5 * z1.mean(1, keepdim=True) + x0
    v1 = 2 * z1 + 0.5 * z0.mean(1, keepdim=True) + x1
    e0 = 5 * (v0 + 1) + 7 * (v0 + 1) + v0
    e1 = 5 * (v1 + 1) + 11 * (v1 + 1) + v1
    torch.testing.assert_close(out0, e0)
    torch.testing.assert_close(out1, e1)
    # ablation switches drop exactly one term
    layer.use_generic_ffn = False
    out0, _ = layer(x0, x1, [("assistants", "optical", None)], [("assistants", "sar", None)])
    torch.testing.assert_close(out0, 7 * (v0 + 1) + v0)
    layer.use_generic_ffn, layer.use_assistant_ffn = True, False
    out0, _ = layer(x0, x1, [("assistants", "optical", None)], [("assistants", "sar", None)])
    torch.testing.assert_close(out0, 5 * (v0 + 1) + v0)


def test_real_layer_matches_equations_by_hand():
    torch.manual_seed(2)
    layer = MIALayer(8, 2, 16, 8, "sdpa", ["optical", "sar"], ["optical-sar"], pair_layer=False).eval()
    torch.nn.init.normal_(layer.assistants["sar"].fc2.weight)
    x0, x1 = torch.randn(2, 6, 8), torch.randn(2, 6, 8)
    r0, r1 = [("assistants", "optical", None)], [("assistants", "sar", None)]
    out0, out1 = layer(x0, x1, r0, r1)
    ln1, ln2 = layer.norm1, layer.norm2
    a0, a1 = layer.attn(ln1(x0), ln1(x1))
    v1 = a1 + x1
    e1 = layer.ffn_generic(ln2(v1)) + layer.assistants["sar"](ln2(v1)) + v1
    torch.testing.assert_close(out1, e1)
    # the MSCA message itself: self-attention on image 1 plus cross-attention to image 0
    from ufm_coreg.model.attention import softmax_attention
    att = layer.attn
    z0, z1 = ln1(x0), ln1(x1)
    q1, k1, v1_ = att._qkv(z1)
    _, k0, v0_ = att._qkv(z0)
    msg = att.out_self(softmax_attention(q1, k1, v1_).reshape(2, 6, 8)) + att.out_cross(
        softmax_attention(q1, k0, v0_).reshape(2, 6, 8))
    torch.testing.assert_close(a1, msg)


def test_fresh_assistants_are_zero_perturbations(model):
    for name, p in model.named_parameters():
        if ".assistants." in name or ".pair_assistants." in name:
            if ".fc2." in name:
                assert float(p.detach().abs().max()) == 0.0, name


def test_unknown_modality_lists_known_names(model):
    img = torch.rand(1, 1, 16, 16)
    with pytest.raises(ModalityError) as e:
        model.extract(img, img, ("optical", "lidar"))
    assert "optical" in str(e.value) and "sar" in str(e.value) and "lidar" in str(e.value)
    with pytest.raises(ModalityError) as e:  # known to the registry, not to this model
        model.extract(img, img, ("optical", "thermal"))
    assert "add_modality" in str(e.value)


def test_add_modality_keeps_existing_outputs():
    torch.manual_seed(3)
    m = UFM(small_cfg()).eval()
    # make existing assistants non-trivial so that a wrong wiring would show
    for name, p in m.named_parameters():
        if ".fc2." in name:
            torch.nn.init.normal_(p, std=0.05)
    x0, x1 = torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32)
    ids = (torch.tensor([0, 0]), torch.tensor([5, 9]), torch.tensor([6, 10]))
    with torch.no_grad():
        before = {p: m.fine_predict(m.extract(x0, x1, p), *ids)["kpts1"] for p in [("optical", "sar"), ("nir", "nir")]}
        generic = m.fine_predict(m.extract(x0, x1, ("optical", "optical")), *ids)["kpts1"]
    new_pairs = m.add_modality("thermal", init_from="generic")
    assert new_pairs == ["optical-thermal", "sar-thermal", "nir-thermal"]
    assert m.cfg.modalities[-1] == "thermal" and "sar-thermal" in m.cfg.pairs
    assert "coarse_mia.layers.0.assistants.thermal.fc1.weight" in m.state_dict()
    assert "fine_mia.layers.1.pair_assistants.nir__thermal.fc2.weight" in m.state_dict()
    with torch.no_grad():
        for p, k in before.items():
            torch.testing.assert_close(m.fine_predict(m.extract(x0, x1, p), *ids)["kpts1"], k)
        # copying from optical: thermal-thermal behaves exactly like optical-optical
        m2 = UFM(small_cfg()).eval()
        m2.load_state_dict({k: v for k, v in m.state_dict().items() if "thermal" not in k})
        m2.add_modality("thermal", init_from="optical")
        torch.testing.assert_close(m2.fine_predict(m2.extract(x0, x1, ("thermal", "thermal")), *ids)["kpts1"], generic)
    with pytest.raises(ModalityError):
        m.add_modality("sar")


def test_config_presets_and_dict_round_trip():
    tiny = UFMConfig.preset("tiny")
    assert tiny == UFMConfig()
    assert UFMConfig.from_dict(tiny.to_dict()) == tiny
    paper = UFMConfig.preset("paper")
    assert paper.n_layers == 9 and paper.d_model == 768
    with pytest.raises(ConfigError):
        UFMConfig.from_dict({**tiny.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError):
        tiny.replace(bogus=1)
    with pytest.raises(ConfigError):
        UFMConfig.preset("huge")
    with pytest.raises(ModalityError):
        UFMConfig(modalities=("optical", "lidar"))
    assert tiny.replace(pairs=("sar-optical",)).pairs == ("optical-sar",)


def test_paper_preset_constructible():
    with torch.device("meta"):
        m = UFM(UFMConfig.preset("paper"))
    assert len(m.coarse_mia.layers) == 9
    assert m.coarse_mia.layers[0].attn.q.weight.shape == (768, 768)
    assert sum(p.numel() for p in m.parameters()) > 50_000_000


@pytest.mark.parametrize("kind", ["linear", "sdpa"])
def test_msca_batched_path_equals_separate_path(kind):
    """The fused path (both images in one batch, swapped K/V) equals the per-image path."""
    from ufm_coreg.model.attention import MSCA

    torch.manual_seed(4)
    att = MSCA(8, 2, kind)
    z0, z1 = torch.randn(2, 10, 8), torch.randn(2, 10, 8)
    m0 = torch.rand(2, 10) > 0.3
    m1 = torch.rand(2, 10) > 0.3
    fused = att(z0, z1, m0, m1)
    # the separate path runs when the token counts differ: pad image 1 with one masked token
    z1p = torch.cat([z1, torch.randn(2, 1, 8)], 1)
    m1p = torch.cat([m1, torch.zeros(2, 1, dtype=torch.bool)], 1)
    sep = att(z0, z1p, m0, m1p)
    torch.testing.assert_close(fused[0], sep[0])
    torch.testing.assert_close(fused[1], sep[1][:, :10])


def test_linear_attention_half_precision_does_not_overflow():
    from ufm_coreg.model.attention import linear_attention

    torch.manual_seed(5)
    q, k, v = (torch.randn(1, 4096, 2, 16) * 3 for _ in range(3))
    ref = linear_attention(q, k, v)
    half = linear_attention(q.half(), k.half(), v.half())
    assert half.dtype == torch.float16 and torch.isfinite(half).all()
    torch.testing.assert_close(half.float(), ref, atol=2e-2, rtol=2e-2)
