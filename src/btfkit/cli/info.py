"""``btfkit info``: what a session, cube, fit or calibration file holds."""

from __future__ import annotations

import json
import math

from .. import progress as _progress
from .overwrite import add_force, staged_file

__all__ = ["register"]


def register(sub) -> None:
    """Adds the ``info`` parser."""
    p = sub.add_parser("info", help="what a session, cube, fit or calibration file holds",
                       description="btfkit info PATH [--json] [--sheet PNG]: shapes, attributes, mask statistics by "
                                   "reason, value ranges, per-camera and per-light summaries (docs/info.md)")
    p.add_argument("path", help="dataset folder, cube folder (zarr), fit folder or calibration JSON")
    p.add_argument("--json", action="store_true", help="print the same as JSON")
    p.add_argument("--sheet", default=None, metavar="PNG",
                   help="also write a thumbnail sheet: (view, light) images of a cube, parameter maps of a fit")
    add_force(p, "a --sheet PNG")
    p.add_argument("--views", type=int, default=6, help="--sheet of a cube: views shown, spread evenly (default 6)")
    p.add_argument("--lights", type=int, default=8, help="--sheet of a cube: lights shown, spread evenly (default 8)")
    p.set_defaults(run=_cmd_info)


def _cmd_info(a) -> int:
    from ..errors import ConfigError
    from ..store.info import describe, detect, format_info, write_sheet

    if a.views < 1 or a.lights < 1:
        raise ConfigError(f"--views {a.views} / --lights {a.lights}: at least 1 each")
    if detect(a.path)[0] == "cube":  # the others are read at once
        with _progress.progress("info (tiles)", None) as up:
            info = describe(a.path, progress=up)
    else:
        info = describe(a.path)
    if a.sheet:
        with _progress.progress("sheet (tiles)", None) as up:
            with staged_file(a.sheet, a.force) as tmp:
                info["sheet"] = write_sheet(a.path, tmp, max_views=a.views, max_lights=a.lights, progress=up)
            info["sheet"] = _sheet_named(info["sheet"], tmp, a.sheet)
    if a.json:
        print(json.dumps(_finite(info), indent=2, default=str, allow_nan=False))
    else:
        print(format_info(info))
        if a.sheet:
            print(f"  sheet          {a.sheet}")
    return 0


def _sheet_named(sheet, tmp, path):
    """``write_sheet``'s answer with the sheet's own path for the temporary one it was written to."""
    if isinstance(sheet, dict):
        return {k: _sheet_named(v, tmp, path) for k, v in sheet.items()}
    return path if str(sheet) == str(tmp) else sheet


def _finite(x):
    """``x`` with NaN and ±inf (from attributes written elsewhere) as null: strict JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x
