"""TOML loading with one-line errors that name the file and the key path."""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from ..errors import ConfigError

M = TypeVar("M", bound=BaseModel)

__all__ = ["load_toml", "parse_toml", "dump_toml", "default_rig", "format_validation_error", "validation_problems",
           "infer_kind", "check_toml"]


def _key_path(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def format_validation_error(source: str, err: ValidationError) -> str:
    """One line: ``source: key.path: message (got …)`` for the first error."""
    errors = err.errors()
    first = errors[0]
    msg = first["msg"].removeprefix("Value error, ")  # a validator's own words
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "required key is missing"
    got = ""
    if first["type"] not in ("missing",) and "input" in first:
        inp = first["input"]
        if not isinstance(inp, (dict, list)):
            shown = repr(inp)
            got = f" (got {shown if len(shown) <= 80 else shown[:77] + '...'})"
    more = f" [and {len(errors) - 1} more problem(s)]" if len(errors) > 1 else ""
    return f"{source}: {_key_path(first['loc'])}: {msg}{got}{more}"


def validation_problems(source: str, err: ValidationError) -> list[str]:
    """Every problem of ``err``, one line each (as :func:`format_validation_error`)."""
    out = []
    for e in err.errors():
        msg = {"extra_forbidden": "unknown key", "missing": "required key is missing"}.get(
            e["type"], e["msg"].removeprefix("Value error, "))
        got = ""
        if e["type"] != "missing" and "input" in e and not isinstance(e["input"], (dict, list)):
            shown = repr(e["input"])
            got = f" (got {shown if len(shown) <= 80 else shown[:77] + '...'})"
        out.append(f"{source}: {_key_path(e['loc'])}: {msg}{got}")
    return out


def infer_kind(data: dict, models: dict) -> str:
    """The kind (a key of ``models``, name → pydantic model) whose top-level
    fields the table ``data`` shares most keys with (ties: the first)."""
    keys = set(data)
    score = {k: len(keys & set(m.model_fields)) - len(keys - set(m.model_fields)) for k, m in models.items()}
    return max(models, key=lambda k: score[k])


def check_toml(path, models: dict, kind: str | None = None) -> tuple[str, object | None, list[str]]:
    """(kind, the validated model or None, every problem as a line) of a
    TOML file; ``kind`` None: inferred from its keys (:func:`infer_kind`).
    A file that cannot be read or parsed raises ConfigError."""
    path = Path(path)
    text = _read_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    kind = kind or infer_kind(data, models)
    try:
        return kind, models[kind].model_validate(data), []
    except ValidationError as e:
        return kind, None, validation_problems(str(path), e)


def parse_toml(text: str, model: type[M], source: str = "<string>") -> M:
    """Parse TOML text into ``model``; raise ConfigError naming ``source``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(source, e)) from None


def _read_text(path: Path) -> str:
    """The UTF-8 text of the TOML file ``path`` (one-line ConfigError otherwise)."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None


def load_toml(path, model: type[M]) -> M:
    """Load and validate a TOML file."""
    path = Path(path)
    text = _read_text(path)
    return parse_toml(text, model, str(path))


def default_rig():
    """The embedded simulated dome (``btfkit/config/default_rig.toml``)."""
    from .models import RigConfig

    text = resources.files(__package__).joinpath("default_rig.toml").read_text(encoding="utf-8")
    return parse_toml(text, RigConfig, "<embedded default rig>")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as a TOML value")


def _toml_table(data: dict, prefix: str, out: list[str]) -> None:
    tables, arrays = [], []
    for key, value in data.items():
        if value is None:
            continue  # TOML has no null: an omitted key takes its default
        if isinstance(value, dict):
            tables.append((key, value))
        elif isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
            arrays.append((key, value))
        else:
            out.append(f"{key} = {_toml_value(value)}")
    for key, value in tables:
        out += ["", f"[{prefix}{key}]"]
        _toml_table(value, f"{prefix}{key}.", out)
    for key, items in arrays:
        for item in items:
            out += ["", f"[[{prefix}{key}]]"]
            _toml_table(item, f"{prefix}{key}.", out)


def dump_toml(model: BaseModel) -> str:
    """A config model as TOML text that :func:`parse_toml` reads back to an equal model."""
    out: list[str] = []
    _toml_table(model.model_dump(mode="json"), "", out)
    return "\n".join(out).lstrip("\n") + "\n"
