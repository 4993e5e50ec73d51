"""Shared fixtures: the shared data folder (skip with a reason when absent) and small rasters."""
from __future__ import annotations

import pytest

from ufm_coreg.datasets import data_root


@pytest.fixture(scope="session")
def shared_data():
    root = data_root()
    if root is None:
        pytest.skip("../shared/data is absent (set UFM_COREG_DATA to the shared data folder to run this test)")
    return root
