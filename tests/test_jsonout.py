"""rtcore.jsonout: the tools' JSON is strict JSON (no NaN / Infinity), numpy values included."""

from __future__ import annotations

import enum
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rtcore import jsonout
from rtcore.runtime.timing import Histogram
from tests import strict_json


class _Colour(enum.Enum):
    RED = "red"


def test_non_finite_floats_become_null_at_any_depth():
    obj = {"a": math.nan, "b": [1.5, math.inf, (-math.inf, 2)], "c": {"d": np.float64("nan"), "e": 0.0}}
    text = jsonout.dumps(obj)
    assert "NaN" not in text and "Infinity" not in text
    assert strict_json.loads(text) == {"a": None, "b": [1.5, None, [None, 2]], "c": {"d": None, "e": 0.0}}


def test_numpy_values_enums_and_paths():
    obj = {"i": np.int64(7), "f": np.float32(0.5), "b": np.bool_(True), "arr": np.array([[1.0, np.nan]]),
           "colour": _Colour.RED, "path": Path("out/run.mcap")}
    assert strict_json.loads(jsonout.dumps(obj)) == {
        "i": 7, "f": 0.5, "b": True, "arr": [[1.0, None]], "colour": "red", "path": "out/run.mcap"}


def test_finite_values_are_unchanged():
    obj = {"x": [0.1, -2.5e-300, 1e300, 3, True, None, "s"]}
    assert json.loads(jsonout.dumps(obj)) == obj


def test_something_that_is_not_json_is_an_error_not_a_string():
    with pytest.raises(TypeError, match="not JSON: object"):
        jsonout.dumps({"x": object()})


def test_an_empty_histogram_summary_is_null_not_nan():
    # What `rtcore bench --json --backend can` prints for between_cycles_us, which stays empty there.
    from rtcore.cli.bench import figures

    s = figures(Histogram())
    assert s["count"] == 0 and math.isnan(s["median"])
    assert strict_json.loads(jsonout.dumps(s)) == {k: 0 if k == "count" else None for k in s}


@pytest.mark.parametrize("text", ['{"x": NaN}', '[Infinity]', '{"x": [1, -Infinity]}'])
def test_the_strict_parser_rejects_non_finite_constants(text):
    with pytest.raises(ValueError, match="not JSON"):
        strict_json.loads(text)
