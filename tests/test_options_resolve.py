"""``dve_rllib.options.resolve_options``: the opening the config resolvers share."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dve_rllib.options import is_int, is_number, resolve_options, suggestion

DEFAULTS = {"frame_width": 64, "frame_height": 64, "cache_dir": None}


def test_defaults_are_merged_into_a_new_dict():
    given = {"frame_width": 32}
    resolved = resolve_options(given, DEFAULTS)
    assert resolved == {"frame_width": 32, "frame_height": 64, "cache_dir": None}
    assert given == {"frame_width": 32} and resolve_options(None, DEFAULTS) == DEFAULTS


def test_unknown_keys_raise_with_a_suggestion_or_are_dropped_or_kept():
    with pytest.raises(ValueError) as caught:
        resolve_options({"width": 1, "zzz": 2}, DEFAULTS)
    assert str(caught.value) == (
        "config keys ['width', 'zzz']: allowed are frame_width, frame_height, cache_dir"
        "; did you mean 'frame_width'?"
    )
    with pytest.raises(ValueError, match=r"^bad: \['zzz'\]$"):
        resolve_options({"zzz": 2}, DEFAULTS, message=lambda keys: f"bad: {keys}")
    assert resolve_options({"split": "train"}, DEFAULTS, unknown="drop") == DEFAULTS
    assert resolve_options({"split": "train"}, DEFAULTS, unknown="keep")["split"] == "train"
    with pytest.raises(ValueError, match="unknown='ignore'"):
        resolve_options({}, DEFAULTS, unknown="ignore")


def test_a_dataclass_is_read_as_its_fields():
    @dataclasses.dataclass
    class Config:
        frame_width: int = 16
        vf_share_layers: bool = True

    resolved = resolve_options(Config(), DEFAULTS, unknown="keep")
    assert resolved["frame_width"] == 16 and resolved["vf_share_layers"] is True


def test_type_checks_refuse_bools():
    assert is_int(3) and is_int(np.int64(3)) and not is_int(True) and not is_int(3.0)
    assert is_number(3.5) and not is_number(np.bool_(True)) and not is_number("3")
    assert suggestion(7, ["a"]) == "" and suggestion("xyz", ["frame_width"]) == ""
