"""Configuration values checked against their field's type.

A value set on the command line (``--set tau=0.005``) arrives as text and
is parsed by the type of the field it sets; a value from Python or from a
checkpoint must already have that type. Both are refused with a
:class:`~dytact_core.errors.ConfigError` naming the field and the value
when they do not fit: a float that is not finite, a word that is not a
boolean, a number that is not an integer, a scalar for a whole section;
and a device this machine does not have.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
import types
import typing
from typing import Any

import numpy as np
import torch

from dytact_core.errors import ConfigError

_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")
_NONE = ("none", "null")
_INT = re.compile(r"^[+-]?\d+$")


@functools.lru_cache(maxsize=None)
def field_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type annotation of a config dataclass."""
    return typing.get_type_hints(cls)


def typed_value(cls: type, name: str, value: Any, where: str, key: str, text: bool) -> Any:
    """`value` as the type of field `name` of `cls`.

    Parameters
    ----------
    cls, name : the dataclass and the field being set
    value : the new value
    where, key : for messages: the config's name and the key as the user wrote it
    text : whether a string may stand for a value of another type (command-line text)

    Raises
    ------
    ConfigError
        The value does not fit the field's type.
    """
    hint = field_types(cls)[name]
    if text and isinstance(value, str):
        return check_value(_parse(value, hint, where, key), hint, where, key, shown=value)
    return check_value(value, hint, where, key)


def check_value(value: Any, hint: Any, where: str, key: str, shown: str | None = None) -> Any:
    """`value` if it fits type `hint` (ints are widened to float, lists become tuples), else ConfigError.

    `shown` is what the user wrote, when `value` was parsed from it: the
    message quotes that rather than the parsed value.
    """
    got = repr(value) if shown is None else repr(shown)

    def refuse(expected: str) -> ConfigError:
        return ConfigError(f"{where}: field {key!r} must be {expected}, got {got}")

    if dataclasses.is_dataclass(hint):
        if not isinstance(value, hint):
            names = [f.name for f in dataclasses.fields(hint)]
            raise ConfigError(f"{where}: field {key!r} is a section, not a value: set one of its fields "
                              f"('{key}.<name>', <name> one of {names}), got {got}")
        return value
    if hint is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise refuse("true or false")
        return bool(value)
    if hint is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            raise refuse("an integer")
        return int(value)
    if hint is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise refuse("a number")
        if not math.isfinite(value):
            raise refuse("a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise refuse("a string")
        return value
    inner = _optional(hint)
    if inner is not None:
        return None if value is None else check_value(value, inner, where, key, shown)
    if typing.get_origin(hint) is tuple:
        items = _tuple_items(hint)
        if not isinstance(value, (tuple, list)) or (items[-1] is not Ellipsis and len(value) != len(items)):
            raise refuse(f"{len(items)} values" if items[-1] is not Ellipsis else "a list of values")
        return tuple(check_value(v, items[0] if items[-1] is Ellipsis else items[i], where, f"{key}[{i}]",
                                 None if shown is None else str(v))
                     for i, v in enumerate(value))
    # A type this module does not know: left to the field's own checks.
    return value


def _parse(text: str, hint: Any, where: str, key: str) -> Any:
    """Command-line text as a value of type `hint` (still to be checked by :func:`check_value`)."""
    word = text.strip().lower()
    if hint is bool:
        if word in _TRUE or word in _FALSE:
            return word in _TRUE
        raise ConfigError(f"{where}: field {key!r} must be true or false "
                          f"({'/'.join(_TRUE)} or {'/'.join(_FALSE)}), got {text!r}")
    if hint is int:
        if not _INT.match(word):
            raise ConfigError(f"{where}: field {key!r} must be an integer, got {text!r}")
        return int(word)
    if hint is float:
        try:
            return float(word)
        except ValueError:
            raise ConfigError(f"{where}: field {key!r} must be a number, got {text!r}") from None
    inner = _optional(hint)
    if inner is not None:
        return None if word in _NONE else _parse(text, inner, where, key)
    if typing.get_origin(hint) is tuple:
        items = _tuple_items(hint)
        body = text.strip()
        if body[:1] in "[(" and body[-1:] in "])":
            body = body[1:-1]
        parts = body.split(",") if body.strip() else []
        return tuple(_parse(p, items[0] if items[-1] is Ellipsis else items[min(i, len(items) - 1)], where,
                            f"{key}[{i}]") for i, p in enumerate(parts))
    return text


def _optional(hint: Any) -> Any | None:
    """X for a hint ``X | None``; None for any other hint."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0]
    return None


def _tuple_items(hint: Any) -> tuple:
    return typing.get_args(hint) or (Any, Ellipsis)


def devices_here() -> list[str]:
    """The torch devices this machine has, as device strings."""
    found = ["cpu"]
    if torch.cuda.is_available():
        found += ["cuda"] + [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    if torch.backends.mps.is_available():
        found.append("mps")
    return found


def check_device(device: str, where: str) -> None:
    """Raise ConfigError unless `device` names a torch device this machine has."""
    here = devices_here()
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"{where}: field 'device' is {device!r}, not a torch device; devices here: {here}") from None
    if dev.type == "cpu" or (dev.type in here and (dev.index is None or f"{dev.type}:{dev.index}" in here)):
        return
    raise ConfigError(f"{where}: field 'device' is {device!r}, which this machine does not have; "
                      f"devices here: {here}")
