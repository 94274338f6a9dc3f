"""Checking user input against a schema: one line naming the file and the dotted key.

Every input of the project (run configuration, sweep configuration, scenario, native manifest,
the command line's numeric options) is described by a pydantic model; :func:`check` validates a
plain value against it and turns the first problem into a :class:`ConfigError` such as
``mrclam.toml: estimators.gtsam.robust_kernel: must be > 0, got -1``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, TypeAdapter, ValidationError

from .errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def _plain(value: Any) -> str:
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def describe(error: dict[str, Any]) -> str:
    """A short sentence for one of pydantic's error entries."""
    kind, ctx, value = error["type"], error.get("ctx") or {}, error.get("input")
    got = f", got {_plain(value)}"
    bounds = {"greater_than": ("> ", "gt"), "greater_than_equal": (">= ", "ge"),
              "less_than": ("< ", "lt"), "less_than_equal": ("<= ", "le")}
    if kind in bounds:
        word, key = bounds[kind]
        return f"must be {word}{ctx[key]}{got}"
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "required key is missing"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}{got}"
    if kind in ("float_type", "float_parsing", "int_type", "int_parsing", "int_from_float"):
        what = "an integer" if kind.startswith("int") else "a number"
        return f"expected {what}{got}"
    if kind in ("bool_type", "bool_parsing"):
        return f"expected true or false{got}"
    if kind in ("string_type",):
        return f"expected a string{got}"
    if kind in ("dict_type", "model_type", "model_attributes_type", "dataclass_type"):
        return f"must be a table{got}"
    if kind in ("list_type", "tuple_type"):
        return f"must be a list{got}"
    if kind == "finite_number":
        return f"must be finite{got}"
    message = str(error.get("msg", kind))
    for prefix in ("Value error, ", "Assertion failed, "):
        if message.startswith(prefix):
            message = message[len(prefix):]
    return message


def dotted(loc: Sequence[Any], prefix: Sequence[str] = ()) -> str:
    parts = [*prefix, *(str(p) for p in loc if not str(p).startswith("function-"))]
    return ".".join(parts) if parts else "<top>"


def as_config_error(exc: ValidationError, source: str | Path, prefix: Sequence[str] = (),
                    known: Sequence[str] | None = None) -> ConfigError:
    """The first problem of a validation error as the project's one-line error."""
    error = exc.errors()[0]
    message = describe(error)
    if error["type"] == "extra_forbidden" and known:
        message += f"; known: {', '.join(known)}"
    return ConfigError(source, dotted(error["loc"], prefix), message)


def check(model: type[M], data: Any, source: str | Path, prefix: Sequence[str] = ()) -> M:
    """``model`` validated from ``data`` (a dict from TOML, or keyword values), or a ConfigError
    naming ``source`` and the dotted key of the first problem."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        known = None
        if exc.errors()[0]["type"] == "extra_forbidden":
            known = known_keys(model, exc.errors()[0]["loc"][:-1])
        raise as_config_error(exc, source, prefix, known) from None


def check_value(kind: Any, value: Any, source: str, key: str) -> Any:
    """One value (for example a command-line option) checked against an annotated type."""
    try:
        return TypeAdapter(kind).validate_python(value)
    except ValidationError as exc:
        raise ConfigError(source, key, describe(exc.errors()[0])) from None


def known_keys(model: type[BaseModel], loc: Sequence[Any]) -> list[str] | None:
    """The field names of the (nested) model at ``loc``, for an unknown-key message."""
    current: Any = model
    for part in loc:
        fields = getattr(current, "model_fields", None)
        if fields is None or part not in fields:
            return None
        current = fields[part].annotation
    fields = getattr(current, "model_fields", None)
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
