"""What a command prints: its text, or with ``--json`` the same facts as one
JSON document on stdout (numbers as numbers, NaN and infinities as null,
dataclasses as objects, arrays as lists, paths as strings)."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np

__all__ = ["add_json", "emit", "to_jsonable"]


def add_json(parser, what: str = "the result") -> None:
    """``--json`` on ``parser``."""
    parser.add_argument("--json", action="store_true", help=f"print {what} as JSON on stdout (for scripts)")


def to_jsonable(x):
    """``x`` with everything JSON cannot hold turned into what it can."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return to_jsonable({f.name: getattr(x, f.name) for f in dataclasses.fields(x)})
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.generic):
        return to_jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (Path, _dt.datetime, _dt.date)):
        return str(x) if isinstance(x, Path) else x.isoformat()
    if x is None or isinstance(x, (bool, int, str)):
        return x
    return str(x)


def emit(args, data, text: str | None = None) -> None:
    """Print ``data`` as JSON when the command was given ``--json``, else
    ``text`` (nothing when None)."""
    if getattr(args, "json", False):
        print(json.dumps(to_jsonable(data), indent=2, allow_nan=False))
    elif text is not None:
        print(text)
