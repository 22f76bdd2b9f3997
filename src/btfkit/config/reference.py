"""The configuration reference (docs/configuration.md), written from the
models themselves so that it lists every key with its default, range and
help: ``python -m btfkit.config.reference > docs/configuration.md``."""

from __future__ import annotations

import enum
import json
import re
import types
import typing

import annotated_types as at
from pydantic import BaseModel

from .models import FittingConfig, LafortuneFitConfig, ProcessingConfig
from .run import RunConfig, RunRenderConfig

__all__ = ["SECTIONS", "reference_markdown"]

#: (title, model, where its keys are read) of every stage's configuration.
SECTIONS: tuple = (
    ("Processing", ProcessingConfig,
     "`btfkit process --config FILE` (the keys at the top level) and the `[processing]` table of a run TOML. "
     "No command-line option of `process` sets one of these keys."),
    ("Fit", FittingConfig,
     "`btfkit fit --config FILE` (the keys at the top level) and the `[fit]` table of a run TOML. Each key is "
     "also an option of `btfkit fit` (`lobe_type` is `--lobe-type`, …); an option given on the command line "
     "wins over the file, the file over the defaults below."),
    ("Run", RunConfig,
     "`btfkit run --config FILE`: the tables above and the report's renders, plus `workers`."),
    ("Run: render", RunRenderConfig, "The `[render]` table of a run TOML."),
    ("Lafortune fit (FitOptions)", LafortuneFitConfig,
     "Not read from a file: `btfkit.fitting.FitOptions` in code. The fit stage's keys set "
     "`n_lobes` (`lobes`), `isotropic` (`lobe_type`), `mode`, `select`, `tolerance`, `residual_rank`, "
     "`clusters` and `seed`; `cos_included` follows the cube; the others keep these defaults."),
)


def _type(t) -> str:
    origin = typing.get_origin(t)
    args = typing.get_args(t)
    if origin is typing.Literal:
        return " \\| ".join(json.dumps(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " \\| ".join("null" if a is type(None) else _type(a) for a in args)
    if origin is typing.Annotated:
        return _type(args[0])
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"[{_type(args[0])}, …]"
        return "[" + ", ".join(_type(a) for a in args) + "]"
    if origin in (list, dict):
        return f"{origin.__name__}[{', '.join(_type(a) for a in args)}]"
    if isinstance(t, type) and issubclass(t, BaseModel):
        return "table"
    return {bool: "bool", int: "int", float: "float", str: "str"}.get(t, getattr(t, "__name__", str(t)))


def _metadata(info) -> list:
    """The constraints of a field, also those inside an optional type (``PositiveFloat | None``)."""
    found = list(info.metadata)
    for a in typing.get_args(info.annotation):
        if typing.get_origin(a) is typing.Annotated:
            for m in a.__metadata__:
                found.extend(getattr(m, "metadata", [m]))
    return found


def _range(info) -> str:
    out = []
    for m in _metadata(info):
        for cls, sym in ((at.Gt, ">"), (at.Ge, "≥"), (at.Lt, "<"), (at.Le, "≤")):
            if isinstance(m, cls):
                out.append(f"{sym} {getattr(m, cls.__name__.lower())}")
        if isinstance(m, at.MinLen):
            out.append(f"length ≥ {m.min_length}")
    return ", ".join(out)


def _default(info) -> str:
    if info.default_factory is not None:
        value = info.default_factory()
    else:
        value = info.default
    if isinstance(value, BaseModel):
        return "(table)"
    if isinstance(value, enum.Enum):
        value = value.value
    text = json.dumps(value, ensure_ascii=False)
    return f"`{text}`" if len(text) <= 60 else f"`{text[:57]}…`"


def _table(model: type[BaseModel]) -> list[str]:
    lines = ["| key | type | default | range | meaning |", "|---|---|---|---|---|"]
    for name, info in model.model_fields.items():
        desc = (info.description or "").replace("|", "\\|")
        lines.append(f"| `{name}` | {_type(info.annotation)} | {_default(info)} | {_range(info)} | {desc} |")
    return lines


def reference_markdown() -> str:
    """The text of docs/configuration.md: one table per stage's model (key, type, default, range, meaning).

    Returns
    -------
    str
        Markdown.
    """
    lines = [
        "# Configuration reference",
        "",
        "Every key of every stage's configuration, with its default and range: written from the models "
        "in `btfkit.config` (`python -m btfkit.config.reference > docs/configuration.md`; a test checks "
        "that this file is up to date). Unknown keys are errors; a value out of range is refused when the "
        "file is loaded, with one line naming the file and the key (`btfkit config check FILE` lists "
        "every problem). `null` in a default means the key is unset (leave it out of the file).",
    ]
    for title, model, where in SECTIONS:
        doc = re.sub(r":\w+:`([^`]+)`", r"`\1`", (model.__doc__ or "").strip().split("\n\n")[0]).replace("``", "`")
        lines += ["", f"## {title}", "", " ".join(doc.split()), "", where, ""] + _table(model)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(reference_markdown(), end="")
