"""JSON summaries that are JSON: NaN and ±inf written as null (the standard has no NaN)."""

from __future__ import annotations

import json
import math

import numpy as np


def json_safe(obj):
    """`obj` with numpy arrays and scalars as lists and numbers, and every non-finite float
    (NaN, ±inf) as None, recursively through dicts, lists and tuples."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "__array__") and not isinstance(obj, str | bytes):  # jax arrays
        return json_safe(np.asarray(obj).tolist())
    return obj


def write_json(path, obj, indent: int = 1) -> None:
    """Write `json_safe(obj)` to `path` (strict JSON: `allow_nan=False`)."""
    text = json.dumps(json_safe(obj), indent=indent, allow_nan=False)
    with open(path, "w") as fh:
        fh.write(text)
