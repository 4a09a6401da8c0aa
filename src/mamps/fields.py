"""Checks of config fields, each refusal in the same words: `name=value is invalid: ...`.

The frozen config dataclasses (`CarWorld`, `TrainConfig`, `PPOConfig`, ...) validate their
fields with these in `__post_init__`, before anything is compiled; the command line maps the
field names in the messages to its flags (`mamps.options.flag_message`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable


def require(ok: bool, name: str, value: object, want: str) -> None:
    """Raise `ValueError("name=value is invalid: it must be want.")` unless `ok`."""
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid: it must be {want}.")


def is_number(value: object) -> bool:
    """Whether `value` is an int or a float (not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def whole_numbers(config: object, names: Iterable[str], low: int = 1) -> None:
    """Each field is an integer >= `low`."""
    for name in names:
        value = getattr(config, name)
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= low
        require(ok, name, value, f"an integer >= {low}")


def positive_numbers(config: object, names: Iterable[str]) -> None:
    """Each field is a finite number > 0."""
    for name in names:
        value = getattr(config, name)
        ok = is_number(value) and math.isfinite(value) and value > 0
        require(ok, name, value, "a finite number > 0")


def nonnegative_numbers(config: object, names: Iterable[str]) -> None:
    """Each field is a finite number >= 0."""
    for name in names:
        value = getattr(config, name)
        ok = is_number(value) and math.isfinite(value) and value >= 0
        require(ok, name, value, "a finite number >= 0")


def one_of(config: object, name: str, choices: Iterable[str]) -> None:
    """The field is one of `choices`."""
    value, choices = getattr(config, name), tuple(choices)
    if value not in choices:
        raise ValueError(f"{name}={value!r} is invalid: choose one of {', '.join(choices)}.")
