"""Analysis results as plain JSON data: what ``json.dumps`` writes without ``NaN`` or ``Infinity``."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def json_safe(x: Any) -> Any:
    """``x`` with non-finite floats as None, numpy scalars as Python numbers, tuples as lists, keys as text."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return json_safe(x.item())
    return x


__all__ = ["json_safe"]
