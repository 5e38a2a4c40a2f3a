"""Settings as nested groups: the value checks every settings group uses, and the nested-data
conversions every grouped settings class shares.

A grouped settings class (``CompletionSettings``, ``PoseSearchSettings``, ``RegistrationConfig``,
``CCConfig``) is a frozen dataclass whose fields are frozen group dataclasses (plus a few plain
values such as ``seed``), and inherits :class:`GroupedSettings`::

    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 4}})
    s = s.merged({"continuation": {"rounds": 0}})      # a copy with some knobs changed
    data = s.to_dict()                                  # what from_dict reads (JSON-able)

Each group validates its values on construction; a bad value raises
:class:`~scape_core.errors.InputError` naming ``group.field`` and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import fields, is_dataclass, replace
from typing import Any, Mapping

import numpy as np

from scape_core.errors import InputError
from scape_core.validate import is_finite_number, is_int

def check_int(where: str, v: Any, low: int, none_means: str | None = None) -> None:
    """InputError unless ``v`` is an integer >= low (or None, when ``none_means`` says what None does)."""
    if v is None and none_means is not None:
        return
    if not is_int(v) or v < low:
        what = f"an integer >= {low}"
        raise InputError(f"{where} must be {f'null ({none_means}) or ' if none_means else ''}{what}, got {v!r}")


def check_number(where: str, v: Any, low: float = 0.0, low_open: bool = False, high: float = math.inf,
                 none_means: str | None = None) -> None:
    """InputError unless ``v`` is a finite number >= low (> low with ``low_open``), <= high (or
    None, when ``none_means`` says what None does)."""
    if v is None and none_means is not None:
        return
    if not (is_finite_number(v) and (v > low if low_open else v >= low) and v <= high):
        what = f"a number {'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}" if math.isfinite(high) else "")
        raise InputError(f"{where} must be {f'null ({none_means}) or ' if none_means else ''}{what}, got {v!r}")


def check_bool(where: str, v: Any) -> None:
    """InputError unless ``v`` is true or false."""
    if not isinstance(v, (bool, np.bool_)):
        raise InputError(f"{where} must be true or false, got {v!r}")


class GroupedSettings:
    """from_dict / merged / updated / to_dict for a frozen dataclass of settings groups (module
    docstring); its ``__post_init__`` checks that every group field holds its group class.
    ``LABEL`` names the settings in error messages."""

    LABEL = "settings"

    def __post_init__(self) -> None:
        self.check_groups()

    def check_groups(self) -> None:
        """InputError unless every group field holds an instance of its group class."""
        for f in fields(self):
            cls = f.default_factory if callable(f.default_factory) else None
            if cls is not None and is_dataclass(cls) and not isinstance(getattr(self, f.name), cls):
                raise InputError(f"{self.LABEL}: {f.name} must be {cls.__name__}(...) (a table through "
                                 f"from_dict), got {type(getattr(self, f.name)).__name__}")

    @classmethod
    def groups(cls) -> dict[str, type]:
        """Group name -> group class."""
        return {f.name: f.default_factory for f in fields(cls)
                if callable(f.default_factory) and is_dataclass(f.default_factory)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, where: str | None = None):
        """Settings from nested data (a TOML table or JSON object): group tables of field values,
        plus the plain fields; unknown names raise InputError naming ``where``."""
        return cls().merged(d or {}, where)

    def merged(self, changes: Mapping[str, Any], where: str | None = None):
        """A copy with the knobs in ``changes`` (nested like :meth:`from_dict`) set; a group may
        also be given whole, as an instance of its class."""
        where = where or self.LABEL
        groups = self.groups()
        plain = {f.name for f in fields(self)} - set(groups)
        if not isinstance(changes, Mapping):
            raise InputError(f"{where}: expected a table of groups ({', '.join(groups)}), got {type(changes).__name__}")
        top: dict[str, Any] = {}
        for key, val in changes.items():
            if key in plain or (key in groups and is_dataclass(val)):
                top[key] = val
            elif key not in groups:
                raise InputError(f"{where}: unknown group {key!r} (allowed: {', '.join([*groups, *sorted(plain)])})")
            elif not isinstance(val, Mapping):
                raise InputError(f"{where}: {key} must be a table of fields, got {type(val).__name__}")
            else:
                known = {f.name for f in fields(groups[key])}
                bad = [k for k in val if k not in known]
                if bad:
                    raise InputError(f"{where}: unknown field {key}.{bad[0]} (allowed: {', '.join(sorted(known))})")
                current = getattr(self, key)
                # TOML and JSON give lists where a group holds tuples
                top[key] = replace(current, **{k: tuple(v) if isinstance(v, list) and isinstance(getattr(current, k), tuple)
                                               else v for k, v in val.items()})
        return replace(self, **top)

    def updated(self, group: str, **changes: Any):
        """A copy with the fields ``changes`` of the group ``group`` replaced (validated again);
        the same as ``merged({group: changes})``."""
        return self.merged({group: changes})

    def to_dict(self) -> dict[str, Any]:
        """The nested data :meth:`from_dict` reads (JSON-able: tuples become lists)."""
        def plain(v: Any) -> Any:
            if isinstance(v, tuple):
                return [plain(x) for x in v]
            if isinstance(v, (np.integer, np.floating, np.bool_)):
                return v.item()
            return v
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = {g.name: plain(getattr(v, g.name)) for g in fields(v)} if is_dataclass(v) else plain(v)
        return out
