"""``key.sub.field=value`` overrides of nested frozen config dataclasses (command lines, benchmarks).

The ROS nodes declare every scalar config field as a parameter; this is the same naming for plain
command lines, e.g. ``unpose bench --method unpose --set session.prior=wonder3d``. Values are parsed
by the type of the field's current value, so a typo or a wrong type fails before any work starts.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, TypeVar

from unpose_core.errors import UnposeError

if TYPE_CHECKING:
    from collections.abc import Sequence

C = TypeVar("C")


class OverrideError(UnposeError, ValueError):
    """An override names no setting, or its value does not fit the setting's type."""


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def apply_overrides(config: C, assignments: Sequence[str]) -> C:
    """Return ``config`` with every ``dotted.name=value`` of ``assignments`` applied, in order.

    Raises:
        OverrideError: On a malformed assignment, an unknown name (the message lists the known ones), a
            name that is a group rather than a value, or a value that does not parse as the field's type.

    """
    for assignment in assignments:
        key, sep, raw = assignment.partition("=")
        if not sep or not key:
            msg = f"override {assignment!r} is not NAME=VALUE"
            raise OverrideError(msg)
        config = _set(config, key.strip().split("."), raw.strip(), key.strip())
    return config


def _set(obj: C, path: list[str], raw: str, key: str) -> C:
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        msg = f"{key!r}: {type(obj).__name__} has no fields to set"
        raise OverrideError(msg)
    names = [f.name for f in dataclasses.fields(obj) if f.init and not f.name.startswith("_")]
    name = path[0]
    if name not in names:
        msg = f"unknown setting {key!r}: {type(obj).__name__} has {', '.join(names)}"
        raise OverrideError(msg)
    current = getattr(obj, name)
    value = _set(current, path[1:], raw, key) if len(path) > 1 else _parse(raw, current, key)
    return dataclasses.replace(obj, **{name: value})  # type: ignore[type-var]


def _parse(raw: str, current: Any, key: str) -> Any:  # noqa: ANN401 - the field's own type
    if dataclasses.is_dataclass(current):
        msg = f"{key!r} is a group of settings; set one of its fields ({key}.NAME=VALUE)"
        raise OverrideError(msg)
    try:
        if isinstance(current, bool):
            if raw.lower() not in _TRUE | _FALSE:
                raise ValueError(raw)  # noqa: TRY301 - re-raised below as OverrideError with the key
            return raw.lower() in _TRUE
        if isinstance(current, int):
            return int(raw)
        if isinstance(current, float):
            return float(raw)
        if isinstance(current, tuple):
            kinds = {type(x) for x in current} or {str}
            kind = float if float in kinds else kinds.pop()
            return tuple(kind(x) for x in raw.split(",") if x.strip())
    except ValueError:
        msg = f"{key!r}: cannot read {raw!r} as {type(current).__name__}"
        raise OverrideError(msg) from None
    if current is None or isinstance(current, str):
        return raw
    msg = f"{key!r} holds a {type(current).__name__}, which cannot be set from the command line"
    raise OverrideError(msg)
