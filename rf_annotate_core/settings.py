"""Settings given from outside the code (command line, ROS parameters, JSON): a value made
the kind of a config field's default, so that ``2`` sets a float field and ``true`` never
sets a number."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def like_default(value: Any, default: Any) -> Any:
    """``value`` as the kind of ``default``: bool, int (from an integral number), float (from
    any number), str, or a tuple or list of those (each item as the default's first).

    Raises:
        TypeError: ``value`` is not of that kind; the caller names the setting.
    """
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, int):
        if number and float(value).is_integer():
            return int(value)
    elif isinstance(default, float):
        if number:
            return float(value)
    elif isinstance(default, str):
        if isinstance(value, str):
            return value
    elif isinstance(default, tuple | list) and isinstance(value, Sequence) \
            and not isinstance(value, str):
        items = [like_default(v, default[0]) for v in value] if default else list(value)
        return type(default)(items)
    msg = f'{value!r} is not a {type(default).__name__} like {default!r}'
    raise TypeError(msg)


__all__ = ['like_default']
