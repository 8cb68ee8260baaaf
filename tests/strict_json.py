"""Parse the tools' JSON as a strict (RFC 8259) parser does: NaN and Infinity are errors."""

from __future__ import annotations

import json


def _reject(constant: str):
    raise ValueError(f"not JSON: {constant} (RFC 8259 has no NaN or Infinity)")


def loads(text):
    return json.loads(text, parse_constant=_reject)
