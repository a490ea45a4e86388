"""fusiond.shared: the JSON conversion every status document and sidecar goes through."""

import dataclasses
import json
import math

import numpy as np

from fusiond.shared import jsonable, nan_to_none


@dataclasses.dataclass
class _Card:
    name: str
    sigma: float
    rows: tuple


def test_jsonable_gives_plain_json_values_for_every_kind_it_takes():
    x = {1: [True, None, 3, "s", 2.5, float("nan"), float("inf")], "np": np.float64(1.5), "i": np.int64(7),
         "arr": np.arange(3), "card": _Card("c", float("nan"), (np.float32(0.5), 2)), "_private": 1}
    got = jsonable(x, nonfinite=nan_to_none, skip_private=True)
    assert got == {"1": [True, None, 3, "s", 2.5, None, math.inf], "np": 1.5, "i": 7, "arr": [0, 1, 2],
                   "card": {"name": "c", "sigma": None, "rows": [0.5, 2]}}
    assert type(got["np"]) is float and type(got["i"]) is int  # numpy scalars as Python numbers
    assert jsonable(float("nan")) == "nan" and jsonable(float("-inf")) == "-inf"  # the default: text
    json.dumps(got)  # plain values all the way down
