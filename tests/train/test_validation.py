"""Validation during training: held-out pairs through the public Matcher, metrics aggregated."""
from __future__ import annotations


from ufm_coreg.train.config import ValidationSection
from ufm_coreg.train.validation import Validator, load_val_pairs

from _ufm_train_helpers import TINY_OVERRIDES


def test_validator_on_heldout_pairs(shared_data):
    import torch

    from ufm_coreg.model import UFM, UFMConfig

    vcfg = ValidationSection(sets=("srif-product",), categories=("Optical-Optical",), limit=2, max_size=96,
                             threshold=0.0)
    pairs = load_val_pairs(vcfg, shared_data)
    assert len(pairs) == 2 and all(int(p.id) >= 141 for p in pairs)  # SRIF validation pairs only
    assert all(max(p.image0.shape[:2]) <= 96 for p in pairs)
    torch.manual_seed(0)
    model = UFM(UFMConfig.preset("tiny", **TINY_OVERRIDES))
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    res = Validator(pairs, threshold=0.0).run(model)
    for k in ("mma@1", "mma@3", "mma@5", "auc@3", "auc@5", "auc@10", "matches", "srif-product/mma@1"):
        assert k in res
    assert res["n_pairs"] == 2 and res["matches"] > 0  # threshold 0: every mutual nearest neighbour
    assert 0.0 <= res["mma@1"] <= res["mma@3"] <= res["mma@5"] <= 100.0
    assert model.training  # back in training mode, weights untouched
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
