"""guided_from_model takes guided_rematch's pass settings by keyword, and only those."""
import inspect

import numpy as np
import pytest

from ufm_coreg.matching import guided

PASS_SETTINGS = ("iterations", "accept_threshold", "min_matches", "template_size", "step", "search_radius",
                 "accept_step", "settle_fraction", "box_search", "model")


def test_guided_from_model_uses_the_pass_defaults_of_guided_rematch():
    params = inspect.signature(guided.guided_rematch).parameters
    assert guided._PASS_DEFAULTS == {name: params[name].default for name in PASS_SETTINGS}
    assert guided._PASS_DEFAULTS["search_radius"] == 8 and guided._PASS_DEFAULTS["step"] == guided.STEP


@pytest.mark.parametrize("name", ["skip_fraction", "skip_min", "model_threshold", "serch_radius"])
def test_guided_from_model_refuses_a_setting_that_is_not_a_pass_setting(name):
    img, v = np.zeros((64, 64), np.float32), np.ones((64, 64), bool)
    with pytest.raises(TypeError, match=f"guided_from_model\\(\\) got an unexpected keyword argument '{name}'"):
        guided.guided_from_model(img, img, ("optical", "optical"), v, v, np.eye(3), None, **{name: 1})
