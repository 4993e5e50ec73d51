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
