"""Typed fields of JSON read from a file (vrmi.limits.load_json): each takes a field's value
and its name and returns the value, or raises ValueError naming the field and what was wrong
(a missing field is the caller's KeyError).

JSON from a file can hold any type where a number is meant (a string, a bool, which Python
counts as an int, a list of a million numbers), so nothing is converted before its type
and size are known.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def show(value: Any) -> str:
    """value for an error message, short whatever its size."""
    if isinstance(value, (dict, list)):
        return f"a {type(value).__name__} of {len(value)}"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def number(value: Any, key: str, low: float, high: float) -> float:
    if not is_number(value) or not low <= value <= high:
        raise ValueError(f"{key}: expected a number in [{low:g}, {high:g}], got {show(value)}")
    return float(value)


def integer(value: Any, key: str, low: int, high: int) -> int:
    # 640.0 is an integer too: some writers store every number as a float.
    whole = is_number(value) and float(value).is_integer()
    if not whole or not low <= value <= high:
        raise ValueError(f"{key}: expected an integer in [{low}, {high}], got {show(value)}")
    return int(value)


def boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{key}: expected true or false, got {show(value)}")
    return value


def text(value: Any, key: str, max_chars: int, choices: Sequence[str] = ()) -> str:
    if not isinstance(value, str) or not 0 < len(value) <= max_chars:
        raise ValueError(f"{key}: expected a string of 1 to {max_chars} characters, "
                         f"got {show(value)}")
    if choices and value not in choices:
        raise ValueError(f"{key}: expected one of {', '.join(choices)}, got {show(value)}")
    return value


def obj(value: Any, key: str) -> dict:
    if not isinstance(value, dict):
        raise ValueError(f"{key}: expected an object, got {show(value)}")
    return value


def array(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """value, nested lists of finite numbers of exactly this shape, as float64."""
    def fits(item: Any, dims: tuple[int, ...]) -> bool:
        if not dims:
            return is_number(item)
        return isinstance(item, list) and len(item) == dims[0] and \
            all(fits(x, dims[1:]) for x in item)

    if not fits(value, shape):
        raise ValueError(f"{name}: expected {'x'.join(map(str, shape))} finite numbers, "
                         f"got {show(value)}")
    return np.array(value, dtype=np.float64).reshape(shape)


def sized_list(value: Any, key: str, low: int, high: int) -> list:
    """value, a list of low to high items (their types checked by the caller)."""
    if not isinstance(value, list) or not low <= len(value) <= high:
        raise ValueError(f"{key}: expected a list of {low} to {high} items, got {show(value)}")
    return value
