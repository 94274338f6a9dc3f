"""Checking user input against a schema: one line naming the file and the dotted key.

Every input of the project (run configuration, sweep configuration, scenario, native manifest,
the command line's numeric options) is described by a pydantic model; :func:`check` validates a
plain value against it and turns the first problem into a :class:`ConfigError` such as
``mrclam.toml: estimators.gtsam.robust_kernel: must be > 0, got -1``.
"""

from __future__ import annotations

import tomllib
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, TypeAdapter, ValidationError

from estimators.fields import AT_KEY, UNKNOWN_KEY, describe

from .errors import ConfigError

M = TypeVar("M", bound=BaseModel)
__all__ = ["as_config_error", "check", "check_value", "describe", "dotted", "known_keys",
           "read_toml", "replaced"]


def location(error: dict[str, Any]) -> tuple[Any, ...]:
    """An error's location, including the key a validator of the enclosing object named."""
    loc = tuple(error["loc"])
    if error["type"] == AT_KEY:
        loc += tuple((error.get("ctx") or {}).get("at", ()))
    return loc


def dotted(loc: Sequence[Any], prefix: Sequence[str] = ()) -> str:
    """``a.b[2].c`` for pydantic's location ("a", "b", 2, "c"), after ``prefix``."""
    text = ".".join(str(p) for p in prefix)
    for part in loc:
        if str(part).startswith("function-"):
            continue
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text or "<top>"


def first_error(exc: ValidationError) -> dict[str, Any]:
    """The error to report: an unknown key first (a misspelt key usually explains the other
    problems, such as a required key that then seems missing), else the first in field order."""
    errors = exc.errors()
    return next((e for e in errors if e["type"] in UNKNOWN_KEY), errors[0])


def as_config_error(exc: ValidationError, source: str | Path, prefix: Sequence[str] = (),
                    known: Sequence[str] | None = None) -> ConfigError:
    """The first problem of a validation error as the project's one-line error."""
    error = first_error(exc)
    message = describe(error)
    if error["type"] in UNKNOWN_KEY and known:
        message += f"; known: {', '.join(known)}"
    return ConfigError(source, dotted(location(error), prefix), message)


def check(model: type[M], data: Any, source: str | Path, prefix: Sequence[str] = ()) -> M:
    """``model`` validated from ``data`` (a dict from TOML, or keyword values), or a ConfigError
    naming ``source`` and the dotted key of the first problem."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        known = None
        error = first_error(exc)
        if error["type"] in UNKNOWN_KEY:
            known = known_keys(model, error["loc"][:-1])
        raise as_config_error(exc, source, prefix, known) from None


def check_value(kind: Any, value: Any, source: str, key: str) -> Any:
    """One value (for example a command-line option) checked against an annotated type."""
    try:
        return TypeAdapter(kind).validate_python(value)
    except ValidationError as exc:
        error = first_error(exc)
        raise ConfigError(source, dotted(location(error), [key]), describe(error)) from None


def replaced(obj: Any, changes: dict[str, Any], source: str | Path, prefix: Sequence[str] = ()
             ) -> Any:
    """``dataclasses.replace(obj, **changes)`` for a validating dataclass (the sensor, a motion
    model), a bad or unknown value a ConfigError naming ``source`` and ``prefix.key``."""
    import dataclasses

    known = [f.name for f in dataclasses.fields(obj)]
    unknown = [k for k in changes if k not in known]
    if unknown:
        raise ConfigError(source, dotted([unknown[0]], prefix),
                          f"unknown key; known: {', '.join(known)}")
    try:
        return dataclasses.replace(obj, **changes)
    except ValidationError as exc:
        raise as_config_error(exc, source, prefix) from None


def _fields_of(kind: Any) -> dict[str, Any] | None:
    """The fields of a model or pydantic dataclass, looking through Optional, list and tuple."""
    fields = getattr(kind, "model_fields", None)
    if fields is None:
        fields = getattr(kind, "__pydantic_fields__", None)  # a pydantic dataclass
    if fields is None:
        for arg in typing.get_args(kind):
            fields = _fields_of(arg)
            if fields is not None:
                break
    return fields


def known_keys(model: type[BaseModel], loc: Sequence[Any]) -> list[str] | None:
    """The field names of the (nested) model at ``loc``, for an unknown-key message."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):  # an item of a list: the list's item type
            continue
        fields = _fields_of(current)
        if fields is None or part not in fields:
            return None
        current = fields[part].annotation
    fields = _fields_of(current)
    return list(fields) if fields else None


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; a missing file or a syntax error is a ConfigError naming it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(path, "<file>", "is a folder, not a file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "<file>", f"not UTF-8 text ({exc.reason})") from None
    except OSError as exc:
        raise ConfigError(path, "<file>", exc.strerror or str(exc)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", str(exc)) from None
