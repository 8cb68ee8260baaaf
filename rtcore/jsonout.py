"""JSON out of the tools: strict JSON (RFC 8259), which has no NaN or infinity.

Python's ``json`` writes a float NaN as the bare word ``NaN``, which Python reads back
but ``jq``, browsers and most other parsers reject. Every ``--json`` output, summary file
and MCAP JSON message goes through ``dumps``: a non-finite float becomes ``null`` (an empty
histogram's median, a ratio with nothing to divide by), numpy scalars and arrays become
numbers and lists, and anything else that is not JSON is an error, not a silent ``str``.
"""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import PurePath

import numpy as np


def json_safe(obj):
    """``obj`` with non-finite floats as None, numpy values and tuples as plain numbers and
    lists, enums as their value and paths as strings; recursively through dicts and lists."""
    if isinstance(obj, float):                      # np.float64 included
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, Enum):
        return json_safe(obj.value)
    if isinstance(obj, PurePath):
        return str(obj)
    raise TypeError(f"not JSON: {type(obj).__name__} {obj!r:.80}")


def dumps(obj, **kwargs) -> str:
    """``json.dumps`` of ``json_safe(obj)``; never writes NaN or Infinity."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)
