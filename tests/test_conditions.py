"""Scene conditions (spec §5) on hand-picked descriptions, including real nuScenes ones."""

import pytest

from laptnet_cli.conditions import matches_condition
from laptnet_cli.errors import LaptnetError

CASES = [
    ("Night, big street, bus stop, high speed, construction vehicle",
     {"night": True, "rain": False, "day": False, "dry": True}),
    ("Night, after rain, many peds, PMD, ped with bag, jaywalker",
     {"night": True, "rain": True, "day": False, "dry": False}),
    ("Rain, parking lot", {"night": False, "rain": True, "day": True, "dry": False}),
    ("Parking lot, drain cover, nightclub", {"night": False, "rain": False, "day": True, "dry": True}),
    ("RAIN at NIGHT", {"night": True, "rain": True, "day": False, "dry": False}),
]


@pytest.mark.parametrize("description, expected", CASES)
def test_builtin_conditions(description, expected):
    for cond, value in expected.items():
        assert matches_condition(description, cond) is value, (description, cond)
    assert matches_condition(description, "all")


def test_other_words_and_bad_words():
    assert matches_condition("Parking lot, parked cars, jaywalker", "jaywalker")
    assert not matches_condition("Parking lot, parked cars", "park")
    with pytest.raises(LaptnetError, match="--condition"):
        matches_condition("x", "two words")
