"""JSON for people and tools: what the command line and the benchmarks print.

Python's ``json`` writes a NaN or an infinity as ``NaN``/``Infinity``, which is not JSON: ``jq``
and most parsers refuse the whole line. A figure that does not exist (a percentile before any
sample, a ratio over zero) is ``null`` here instead.
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite(value: Any) -> Any:
    """``value`` with every non-finite float (also in nested dicts, lists and tuples) made None."""
    if value.__class__ is float:
        return value if math.isfinite(value) else None
    if isinstance(value, dict):  # (a non-finite float key: json's own text for it, "NaN", a string)
        return {(json.dumps(k) if isinstance(k, float) and not math.isfinite(k) else k): finite(v)
                for k, v in value.items()}  # fmt: skip
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, float):  # a float subclass (numpy's float64)
        return float(value) if math.isfinite(value) else None
    return value


def dumps(value: Any, **kwargs) -> str:
    """``json.dumps`` that writes only JSON: non-finite numbers become ``null``."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)
