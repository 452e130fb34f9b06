"""Scene conditions from free-text descriptions (spec §5): whole-word, case-insensitive matches.

``night`` matches "Night, big street"; ``rain`` matches "Night, after rain" but not "drain".
Built-in: ``all``, ``night``, ``rain``, ``day`` (not night), ``dry`` (not rain); any other word is
matched like night and rain.
"""

from __future__ import annotations

import re

from laptnet_cli.errors import LaptnetError, did_you_mean

BUILTIN_CONDITIONS = ("all", "night", "rain", "day", "dry")
_NEGATED = {"day": "night", "dry": "rain"}


def has_word(description: str, word: str) -> bool:
    """True when ``word`` occurs in ``description`` as a whole word, ignoring case."""
    return re.search(rf"(?<![0-9a-z]){re.escape(word.lower())}(?![0-9a-z])", description.lower()) is not None


def matches_condition(description: str, condition: str) -> bool:
    """Whether a scene with this description belongs to ``condition``."""
    condition = condition.strip().lower()
    if not condition or not re.fullmatch(r"[0-9a-z][0-9a-z_-]*", condition):
        raise LaptnetError(f"--condition: '{condition}' is not a single word")
    if condition == "all":
        return True
    if condition in _NEGATED:
        return not has_word(description, _NEGATED[condition])
    return has_word(description, condition)


def misspelt_builtin(condition: str) -> str:
    """``"; did you mean 'night'?"`` when ``condition`` is not a built-in but close to one (``nigth``), else "".
    Only a condition that matches no scene is refused for it: a real word of the descriptions stays a match."""
    condition = condition.strip().lower()
    return "" if condition in BUILTIN_CONDITIONS else did_you_mean(condition, BUILTIN_CONDITIONS, cutoff=0.7)
