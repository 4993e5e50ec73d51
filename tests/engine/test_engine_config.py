"""CoregConfig: defaults, one merge point (nested or flat), unknown keys and bad values rejected."""
from __future__ import annotations

import dataclasses

import pytest

from ufm_coreg.config import CoregConfig
from ufm_coreg.errors import ConfigError


def test_defaults_and_flat_and_nested_merge():
    cfg = CoregConfig()
    assert cfg.tiling.tile_size == 512 and cfg.fit.transform == "auto" and cfg.output.format == "COG"
    flat = cfg.replace(tile_size=256, matcher="classical", resampling="bilinear")
    nested = CoregConfig.from_dict({"tiling": {"tile_size": 256}, "matching": {"matcher": "classical"},
                                    "output": {"resampling": "bilinear"}})
    assert flat == nested
    assert flat.tiling.tile_size == 256 and flat.matching.matcher == "classical"
    assert cfg.tiling.tile_size == 512  # the original is unchanged (frozen)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.tiling.tile_size = 3


def test_none_values_are_ignored_so_front_ends_can_pass_unset_options():
    cfg = CoregConfig().replace(tile_size=None, matcher=None, overwrite=None)
    assert cfg == CoregConfig()


def test_to_dict_round_trip():
    cfg = CoregConfig().replace(max_tiles=9, creation_options={"COMPRESS": "LZW"}, candidates=("shift", "affine"))
    again = CoregConfig.from_dict(cfg.to_dict())
    assert again == cfg
    assert again.fit.candidates == ("shift", "affine")


@pytest.mark.parametrize("key", ["tile_sise", "tiling.tile_size", "bogus"])
def test_unknown_keys_are_rejected(key):
    with pytest.raises(ConfigError, match="unknown configuration key"):
        CoregConfig().replace({key: 1})


def test_unknown_key_suggests_the_closest():
    with pytest.raises(ConfigError, match="did you mean 'tile_size'"):
        CoregConfig.from_dict({"tile_sise": 3})
    with pytest.raises(ConfigError, match="in section 'tiling'"):
        CoregConfig.from_dict({"tiling": {"max_tile": 3}})


@pytest.mark.parametrize(
    "override",
    [
        {"tile_size": 8}, {"tile_size": -1}, {"tile_overlap": 600}, {"max_tiles": 0}, {"min_valid": 0.0},
        {"min_valid": 1.5}, {"matcher": "magic"}, {"transform": "spline"}, {"resampling": "fancy"},
        {"format": "PNG"}, {"fallback": "affine"}, {"moving_band": 0}, {"work_resolution": -3},
        {"moving_modality": "radar"}, {"block_size": 100}, {"candidates": ()},
    ],
)
def test_bad_values_raise_config_error(override):
    from ufm_coreg.errors import UfmError

    with pytest.raises(UfmError) as info:
        CoregConfig().replace(override)
    assert info.value.exit_code == 2
    assert str(info.value)
