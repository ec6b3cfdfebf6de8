"""A config field and the checks of its value.

`config_field(default, help, check, why)` makes a section's field: its default, what it
does (`metadata["help"]`: `sguide <cmd> --help` and `describe_config` print it), the check
of its value (`metadata["check"]`) and, optionally, why it is so (`metadata["why"]`: the
measurements and history behind a default, which the docs' configuration reference shows
under the help).

A check takes a value and says what is wrong with it ("must be > 0"), or None;
`check_value` (common/config/load.py) runs it and names the section.key, the value and
where it came from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import field
from typing import Any


def split_override(item: str) -> tuple[str, str, str] | None:
    """An override `section.key=value` as (section, key, value text as written), or None
    when it is not of that form (the one reading of the format: --set, presets)."""
    lhs, sep, value = item.partition("=")
    section, dot, key = lhs.strip().partition(".")
    if not sep or not dot:
        return None
    return section, key, value


class ConfigError(ValueError):
    """A bad configuration value: the message names the source, the key and the problem."""


Check = Callable[[Any], "str | None"]


def config_field(
    default: Any, help: str, check: Check | None = None, why: str | None = None
) -> Any:
    """A config field: its default, its help text, the check of its value, and why."""
    metadata: dict[str, Any] = {"help": help, "check": check}
    if why is not None:
        metadata["why"] = why
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=metadata)
    return field(default=default, metadata=metadata)


def positive(value: Any) -> str | None:
    return None if value > 0 else "must be > 0"


def non_negative(value: Any) -> str | None:
    return None if value >= 0 else "must be >= 0"


def at_least(lo: float) -> Check:
    def check(value: Any) -> str | None:
        return None if value >= lo else f"must be >= {lo}"

    return check


def in_range(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> Check:
    text = f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"

    def check(value: Any) -> str | None:
        above = value > lo if lo_open else value >= lo
        below = value < hi if hi_open else value <= hi
        return None if above and below else text

    return check


def one_of(*choices: str) -> Check:
    """The value is one of `choices`; `choices_of` reads them back (one list per choice)."""

    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of {', '.join(choices)}"

    check.choices = choices  # type: ignore[attr-defined]  # read by `choices_of`
    return check


def n_numbers(n: int) -> Check:
    def check(value: Any) -> str | None:
        if len(value) != n:
            return f"must have {n} values"
        for v in value:
            try:
                float(v)
            except (TypeError, ValueError):
                return f"must be {n} numbers"
        return None

    return check
