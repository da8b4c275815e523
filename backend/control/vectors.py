"""Reductions on the few-element arrays of one control step, without numpy's per-call wrapper cost.

``ndarray.any()`` / ``.all()`` go through a Python wrapper that costs more than the work on a 7-vector;
``np.count_nonzero`` is one C call. Same answers, including for NaN (never finite, never "set" by a
comparison).
"""

from __future__ import annotations

import numpy as np


def any_set(mask: np.ndarray) -> bool:
    """True when any element of the boolean array ``mask`` is True."""
    return bool(np.count_nonzero(mask))


def all_set(mask: np.ndarray) -> bool:
    """True when every element of the boolean array ``mask`` is True (also for an empty array)."""
    return int(np.count_nonzero(mask)) == mask.size


def all_finite(x: np.ndarray) -> bool:
    """True when every element of the float array ``x`` is finite (no NaN, no ±inf)."""
    return int(np.count_nonzero(np.isfinite(x))) == x.size
