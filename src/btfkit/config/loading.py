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
    """The first error of a validation as one line: ``source: key.path: message (got …)``.

    Parameters
    ----------
    source : str
        The file (or other source) named at the start.
    err : pydantic.ValidationError

    Returns
    -------
    str
    """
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
    """Every problem of a validation, one line each (as :func:`format_validation_error`).

    Parameters
    ----------
    source : str
    err : pydantic.ValidationError

    Returns
    -------
    list of str
    """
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
    """The kind of configuration a table is: the model whose top-level fields it shares most keys with.

    Parameters
    ----------
    data : dict
        A parsed TOML table.
    models : dict
        Kind → pydantic model class.

    Returns
    -------
    str
        A key of ``models`` (ties: the first).

    Examples
    --------
    >>> from btfkit.config import RigConfig, SessionPlan
    >>> infer_kind({"sample_id": "wool-01", "lights": "all"}, {"rig": RigConfig, "plan": SessionPlan})
    'plan'
    """
    keys = set(data)
    score = {k: len(keys & set(m.model_fields)) - len(keys - set(m.model_fields)) for k, m in models.items()}
    return max(models, key=lambda k: score[k])


def check_toml(path, models: dict, kind: str | None = None) -> tuple[str, object | None, list[str]]:
    """Validate a TOML file and list every problem.

    Parameters
    ----------
    path : path
    models : dict
        Kind → pydantic model class.
    kind : str, optional
        A key of ``models``; None infers it from the file's keys (:func:`infer_kind`).

    Returns
    -------
    kind : str
    model : pydantic.BaseModel or None
        The validated model, None when there are problems.
    problems : list of str
        One line each, naming the file and the key.

    Raises
    ------
    ConfigError
        When the file cannot be read or is not TOML.
    """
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
    """Parse TOML text into ``model``.

    Parameters
    ----------
    text : str
    model : type
        A pydantic model class.
    source : str
        The name in error messages.

    Returns
    -------
    model
        The validated instance.

    Raises
    ------
    ConfigError
        One line naming ``source``, the key and the problem.

    Examples
    --------
    >>> from btfkit.config import ExposureConfig
    >>> parse_toml("brackets_s = [0.01, 0.1]", ExposureConfig).brackets_s
    [0.01, 0.1]
    >>> parse_toml('mode = "sometimes"', ExposureConfig, "plan.toml")
    Traceback (most recent call last):
    ...
    btfkit.errors.ConfigError: plan.toml: mode: Input should be 'fixed' or 'auto' (got 'sometimes')
    """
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
    """Load and validate a TOML file.

    Parameters
    ----------
    path : path
    model : type
        A pydantic model class.

    Returns
    -------
    model
        The validated instance.

    Raises
    ------
    ConfigError
        For a missing or unreadable file, bad TOML or an invalid value, naming
        the file and the key.
    """
    path = Path(path)
    text = _read_text(path)
    return parse_toml(text, model, str(path))


def default_rig():
    """The embedded simulated dome (``btfkit/config/default_rig.toml``).

    Returns
    -------
    RigConfig
    """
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
    """A config model as TOML text that :func:`parse_toml` reads back to an equal model.

    Parameters
    ----------
    model : pydantic.BaseModel

    Returns
    -------
    str

    Examples
    --------
    >>> from btfkit.config import ExposureConfig
    >>> e = ExposureConfig(mode="fixed", brackets_s=[0.01])
    >>> parse_toml(dump_toml(e), ExposureConfig) == e
    True
    """
    out: list[str] = []
    _toml_table(model.model_dump(mode="json"), "", out)
    return "\n".join(out).lstrip("\n") + "\n"
