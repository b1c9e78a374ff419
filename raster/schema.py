"""The checks a scene file's values go through: each takes a value and returns it in its Python form,
or raises Invalid with what was expected (scene.py adds the file and the key)."""
from __future__ import annotations

import math
from typing import Any, Callable

MAX_VALUE = 1e15          # any number in a scene file; products of a few stay far from float32's 3e38


class Invalid(Exception):
    """A value failed its check; the message says what was expected."""


def _num(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise Invalid(f"expected a number, got {_show(v)}")
    if not math.isfinite(v):
        raise Invalid(f"must be finite, got {v}")
    if abs(v) > MAX_VALUE:
        raise Invalid(f"is too large ({v:g}; the limit is {MAX_VALUE:g}, past which float32 arithmetic overflows)")
    return float(v)


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def number(lo: float | None = None, hi: float | None = None, lo_open=False, hi_open=False) -> Callable:
    def check(v):
        x = _num(v)
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise Invalid(f"must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
        if hi is not None and (x > hi or (hi_open and x == hi)):
            raise Invalid(f"must be {'<' if hi_open else '<='} {hi:g}, got {x:g}")
        return x
    return check


def integer(lo: int, hi: int | None = None) -> Callable:
    def check(v):
        if isinstance(v, bool) or not isinstance(v, int):
            raise Invalid(f"expected an integer, got {_show(v)}")
        if v < lo or (hi is not None and v > hi):
            raise Invalid(f"must be between {lo} and {hi}, got {v}" if hi is not None else f"must be >= {lo}, got {v}")
        return v
    return check


def vec3(v: Any) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise Invalid(f"expected a list of 3 numbers, got {_show(v)}")
    return tuple(_num(x) for x in v)


def color(v: Any) -> tuple[float, float, float]:
    """An RGB triple, or one number for grey; never negative."""
    c = (_num(v),) * 3 if isinstance(v, (int, float)) and not isinstance(v, bool) else vec3(v)
    if min(c) < 0:
        raise Invalid(f"must not be negative, got {list(c)}")
    return c


def samples(v: Any) -> int:
    n = integer(1, 4096)(v)
    if n not in (1, 2, 4, 8, 16) and math.isqrt(n) ** 2 != n:
        raise Invalid(f"has no sample pattern for {n} (use 1, 2, 4, 8, 16 or a square such as 64)")
    return n


def choice(*options: str) -> Callable:
    def check(v):
        if not isinstance(v, str):
            raise Invalid(f"expected a string, got {_show(v)}")
        if v not in options:
            raise Invalid(f"unknown value {v!r} (choose one of: {', '.join(options)})")
        return v
    return check


def boolean(v: Any) -> bool:
    if not isinstance(v, bool):
        raise Invalid(f"expected true or false, got {_show(v)}")
    return v


def string(v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise Invalid(f"expected a non-empty string, got {_show(v)}")
    if "\x00" in v:                    # no file system, library or shell takes one
        raise Invalid(f"holds a NUL character: {_show(v)}")
    return v
