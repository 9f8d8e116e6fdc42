"""Typed option records (:func:`njf.options.options_from_dict`): what a JSON or Python value may be."""
from __future__ import annotations

import json

import numpy as np
import pytest

from njf.errors import OptionsError
from njf.features import FeatureOptions
from njf.options import options_from_dict


@pytest.mark.parametrize("values, message", [
    # Python's bool is an int, and float("6") is 6.0: both were taken (wks_dim=1, wks_variance=6.0)
    ({"wks_dim": True}, "option 'wks_dim' must be an integer, got True"),
    ({"wks_dim": np.bool_(True)}, "option 'wks_dim' must be an integer, got "),  # np.True_ or True
    ({"wks_variance": False}, "option 'wks_variance' must be a float, got False"),
    ({"wks_variance": "6"}, "option 'wks_variance' must be a float, got '6'"),
    ({"wks_dim": "20"}, "option 'wks_dim' must be an integer, got '20'"),
    ({"wks_dim": 1.5}, "option 'wks_dim' must be an integer, got 1.5"),
    ({"wks_dim": None}, "option 'wks_dim' must be an integer, got None"),
    ({"wks_variance": [6.0]}, "option 'wks_variance' must be a float, got [6.0]"),
    # json.loads reads NaN and Infinity
    (json.loads('{"wks_variance": NaN}'), "option 'wks_variance' must be finite, got nan"),
    (json.loads('{"wks_variance": -Infinity}'), "option 'wks_variance' must be finite, got -inf"),
    (json.loads('{"wks_dim": Infinity}'), "option 'wks_dim' must be an integer, got inf"),
    ({"wks_variance": 10 ** 400}, "option 'wks_variance' must be a float, got 1000"),
])
def test_a_number_option_takes_numbers_only(values, message):
    with pytest.raises(OptionsError) as e:
        options_from_dict(FeatureOptions, values, "model features")
    assert str(e.value).startswith(f"model features: {message}")


def test_a_number_option_takes_whole_floats_and_numpys_numbers():
    o = options_from_dict(FeatureOptions, {"wks_dim": 20.0, "n_eigen": np.int64(48), "wks_variance": np.float32(5.5)})
    assert (o.wks_dim, o.n_eigen, o.wks_variance) == (20, 48, 5.5)
    assert all(type(v) is t for v, t in ((o.wks_dim, int), (o.n_eigen, int), (o.wks_variance, float)))
