"""The grouped settings classes share one set of checks and one nested-data interface."""

from __future__ import annotations

import json

import pytest

from scape_core.completion.search_settings import PoseSearchSettings
from scape_core.completion.settings import CompletionSettings
from scape_core.errors import InputError
from scape_core.registration.config import CCConfig, RegistrationConfig
from scape_core.settings_groups import check_int, check_number

CLASSES = [CompletionSettings, PoseSearchSettings, RegistrationConfig, CCConfig]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_grouped_settings_class_round_trips_through_nested_json(cls):
    s = cls()
    data = json.loads(json.dumps(s.to_dict()))
    assert cls.from_dict(data) == s
    group = next(iter(cls.groups()))
    with pytest.raises(InputError, match=f"unknown field {group}.nope"):
        s.merged({group: {"nope": 1}})
    with pytest.raises(InputError, match="unknown group 'nope'"):
        cls.from_dict({"nope": {}})


def test_the_checks_name_the_field_and_what_is_allowed():
    with pytest.raises(InputError, match=r"x\.y must be an integer >= 1, got 0"):
        check_int("x.y", 0, 1)
    with pytest.raises(InputError, match=r"x\.y must be null \(the default\) or an integer >= 1"):
        check_int("x.y", 1.5, 1, none_means="the default")
    check_int("x.y", None, 1, none_means="the default")
    with pytest.raises(InputError, match=r"x\.z must be a number > 0, got nan"):
        check_number("x.z", float("nan"), 0.0, low_open=True)
    with pytest.raises(InputError, match=r"must be a number >= 0 and <= 1"):
        check_number("x.z", 1.5, 0.0, high=1.0)
    check_number("x.z", 0.0)
