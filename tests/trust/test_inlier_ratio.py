"""The inlier ratio counts only outlier filters, not thinning or the fit cap (a dense, correct scene
must not look like one whose matches are mostly wrong)."""
from __future__ import annotations

import pytest

from ufm_coreg.geo.quality import outlier_survival


def test_thinning_and_cap_do_not_count_as_outliers():
    stages = [
        {"name": "finite", "in": 20000, "out": 20000},
        {"name": "confidence", "in": 20000, "out": 19000},
        {"name": "tile consistency", "in": 19000, "out": 19000},
        {"name": "global model", "in": 19000, "out": 18050},
        {"name": "thinning", "in": 18050, "out": 3000},
        {"name": "independent", "n_in": 3000, "n_out": 2900},
        {"name": "fit cap", "n_in": 2900, "n_out": 1000},
        {"name": "model rejection", "n_in": 1000, "n_out": 990},
    ]
    # 0.95 * 0.95 * 0.99; final/raw would be 990/20000 = 5 %
    assert outlier_survival(stages) == pytest.approx(0.95 * 0.95 * 0.99)


def test_mostly_wrong_matches_give_a_low_ratio():
    stages = [{"name": "confidence", "in": 1000, "out": 300}, {"name": "global model", "in": 300, "out": 30}]
    assert outlier_survival(stages) == pytest.approx(0.03)
    assert outlier_survival([{"name": "thinning", "in": 10, "out": 5}]) is None


def test_the_verdict_refuses_and_warns_on_the_outlier_survival():
    """assess() takes the outlier survival as the inlier ratio: below 5 % it refuses
    (``low_inlier_ratio``), below 20 % it warns (``weak_inlier_ratio``), each with the ratio it judged."""
    import numpy as np

    from ufm_coreg.geo.gcps import GCPSet
    from ufm_coreg.geo.quality import QualityConfig, assess
    from ufm_coreg.geo.transforms import ShiftTransform

    g = np.linspace(20, 490, 12)
    ref = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    rng = np.random.default_rng(0)
    gcps = GCPSet(ref, ref + [2.0, -1.0] + rng.normal(0, 0.05, ref.shape), np.full(len(ref), 0.8),
                  np.full(len(ref), 0.0025), np.zeros(len(ref), int))
    T = ShiftTransform(np.array([2.0, -1.0]))
    kw = dict(valid=np.ones((64, 64), bool), factor=8.0, n_raw=1000)
    wrong = [{"name": "confidence", "in": 1000, "out": 300}, {"name": "global model", "in": 300, "out": 30}]
    v = assess(gcps, T, QualityConfig(), inlier_ratio=outlier_survival(wrong), **kw)
    assert v.status == "refused" and [r.code for r in v.reasons] == ["low_inlier_ratio"]
    assert v.reasons[0].data == {"ratio": 0.03, "n_raw": 1000, "minimum": 0.05}
    weak = [{"name": "confidence", "in": 1000, "out": 150}, {"name": "thinning", "in": 150, "out": 144}]
    w = assess(gcps, T, QualityConfig(), inlier_ratio=outlier_survival(weak), **kw)
    assert w.status == "aligned-with-warnings" and [x.code for x in w.warnings] == ["weak_inlier_ratio"]
    assert w.warnings[0].data == {"ratio": 0.15, "n_raw": 1000, "recommended": 0.2}
