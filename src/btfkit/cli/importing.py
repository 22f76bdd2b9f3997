"""``btfkit import`` and ``btfkit export exr|ubo2014|web``: Bonn BTF databases in; OpenEXR images (a cube),
a UBO2014 DFMF file (a factorized fit) or a WebGL2 page (any fit) out."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import progress as _progress
from .output import add_json, emit
from .overwrite import add_force, staged_file, staged_folder

__all__ = ["register", "parse_indices", "old_export_spelling", "EXPORT_TARGETS"]


def parse_indices(text: str) -> list[int]:
    """``"0,3,5-8"`` → [0, 3, 5, 6, 7, 8] (ranges inclusive)."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected indices like 0,3,5-8, got {text!r}") from None
    if any(i < 0 for i in out):
        raise argparse.ArgumentTypeError(f"indices must be ≥ 0, got {text!r}")
    return out


def register(sub) -> None:
    """Add ``import`` and ``export`` to the top-level subparsers ``sub``."""
    i = sub.add_parser("import", help="import a Bonn BTF dataset (UBO2003 zip/folder, UBO2014 .btf) as a cube")
    i.add_argument("source", help="UBO2003 zip file or folder, or UBO2014 .btf file")
    i.add_argument("--out", required=True, help="cube folder (zarr)")
    i.add_argument("--format", choices=["auto", "ubo2003", "ubo2014"], default="auto",
                   help="the source's format (default: from its name and contents)")
    i.add_argument("--tile", type=int, default=None, help="texel tile of a cube chunk (default 32 UBO2003, 16 UBO2014)")
    i.add_argument("--pitch-mm", type=float, default=None, help="texel pitch for UBO2003 (not in its files)")
    i.add_argument("--memory-mb", type=float, default=None,
                   help="memory bound: UBO2014 refuses a header whose one tile needs more (default 1024), UBO2003 "
                        "rechunks in blocks of this size (default 256)")
    add_force(i, "a cube at --out")
    i.set_defaults(run=_cmd_import)

    e = sub.add_parser(
        "export", help="export a cube as OpenEXR images, a factorized fit as a UBO2014 .btf, or a fit as a web page",
        description="btfkit export exr CUBE --out DIR  |  btfkit export ubo2014 FIT --out FILE.btf  |  "
                    "btfkit export web FIT --out DIR [--single-file].  (The earlier 'btfkit export CUBE|FIT "
                    "[--format exr|ubo2014]' still works and says it is deprecated.)")
    es = e.add_subparsers(dest="export_target", required=True, metavar="TARGET")
    x = es.add_parser("exr", help="one OpenEXR image per (view, light) of a cube",
                      description="btfkit export exr CUBE --out DIR [--views 0,3,5-8] [--lights …] "
                                  "[--precision half|float]")
    x.add_argument("cube", metavar="CUBE", help="cube folder (zarr): a processed, imported or reconstructed cube")
    x.add_argument("--out", required=True, help="output folder (made if missing); one view_V_light_L EXR per pair")
    x.add_argument("--views", type=parse_indices, default=None, help="view indices, e.g. 0,3,5-8 (default all)")
    x.add_argument("--lights", type=parse_indices, default=None, help="light indices, e.g. 0-3 (default all)")
    x.add_argument("--precision", choices=["half", "float"], default="half",
                   help="channel type (default half; a value half cannot hold is an error, use float)")
    add_force(x, "an EXR image in --out")
    add_json(x, "the images written")
    x.set_defaults(run=_cmd_export_exr)
    u = es.add_parser("ubo2014", help="a factorized fit (one cluster) as a Bonn UBO2014 DFMF .btf file",
                      description="btfkit export ubo2014 FIT --out FILE.btf [--scalar half|float]")
    u.add_argument("fit", metavar="FIT", help="fit folder of a factorized fit with one texel cluster")
    u.add_argument("--out", required=True, help=".btf file to write (a file there is replaced only by a complete one)")
    u.add_argument("--scalar", choices=["half", "float"], default="half",
                   help="stored scalar, half (2 bytes, default) or float (4 bytes, for values half cannot hold)")
    add_force(u, "a .btf file at --out")
    add_json(u, "the file written")
    u.set_defaults(run=_cmd_export_ubo2014)
    w = es.add_parser("web", help="a self-contained WebGL2 viewer page of any fit (offline, file://)",
                      description="btfkit export web FIT --out DIR [--single-file] [--cube CUBE]")
    w.add_argument("fit", metavar="FIT", help="fit folder")
    w.add_argument("--out", required=True, help="output folder (made if missing)")
    w.add_argument("--single-file", action="store_true",
                   help="everything in one index.html (default: index.html, material.js, material.json)")
    w.add_argument("--cube", default=None, help="the fitted cube, for a residual's direction tables "
                   "(default: the fit's own tables or source cube)")
    add_force(w, "a file of the page in --out")
    add_json(w, "the files written and their sizes")
    w.set_defaults(run=_cmd_export_web)


EXPORT_TARGETS = ("exr", "ubo2014", "web")
#: the options of the earlier ``btfkit export SOURCE`` that take a value
_OLD_EXPORT_VALUED = {"--out", "--format", "--views", "--lights", "--precision", "--scalar", "--cube", "--log-level"}


def old_export_spelling(argv: list[str], at: int) -> tuple[list[str], str | None]:
    """``btfkit export SOURCE [--format F] …`` (the spelling before the
    targets were subcommands), with the command word at ``argv[at]``, as
    ``btfkit export F SOURCE …``: F is the ``--format`` given, else
    ``ubo2014`` for a fit folder (one with params.zarr) and ``exr`` for
    anything else.  Returns the command line and the deprecation note (None
    when it was not rewritten).

    >>> old_export_spelling(["-q", "export", "c.zarr", "--format=exr", "--out", "d"], 1)[0]
    ['-q', 'export', 'exr', 'c.zarr', '--out', 'd']
    >>> old_export_spelling(["export", "web", "f", "--out", "d"], 0)
    (['export', 'web', 'f', '--out', 'd'], None)
    """
    from pathlib import Path

    if not (at + 1 < len(argv) and argv[at] == "export" and argv[at + 1] not in (*EXPORT_TARGETS, "-h", "--help")):
        return list(argv), None
    rest, fmt, source, i = [], None, None, at + 1
    while i < len(argv):
        arg = argv[i]
        if arg == "--format" or arg.startswith("--format="):
            fmt = arg.split("=", 1)[1] if "=" in arg else (argv[i + 1] if i + 1 < len(argv) else None)
            i += 1 if "=" in arg else 2
            continue
        step = 2 if arg in _OLD_EXPORT_VALUED else 1
        if source is None and not arg.startswith("-"):
            source = arg
        rest += argv[i:i + step]
        i += step
    if source is None:
        return list(argv), None
    target = fmt or ("ubo2014" if (Path(source) / "params.zarr").exists() else "exr")
    what = "CUBE" if target == "exr" else "FIT"
    note = (f"btfkit: note: 'btfkit export {what}{' --format ' + fmt if fmt else ''}' is deprecated; "
            f"it is 'btfkit export {target} {what}' now")
    return argv[:at + 1] + [target] + rest, note


def _cmd_import(a) -> int:
    from ..errors import ConfigError
    from ..processing.formats import detect_format, import_source

    fmt = detect_format(a.source) if a.format == "auto" else a.format
    kwargs = {}
    if a.tile is not None:
        if a.tile < 1:
            raise ConfigError(f"--tile must be ≥ 1, got {a.tile}")
        kwargs["tile"] = a.tile
    if a.pitch_mm is not None:
        if fmt != "ubo2003" or not a.pitch_mm > 0:
            raise ConfigError("--pitch-mm takes a positive value and applies to UBO2003 only")
        kwargs["pitch_m"] = a.pitch_mm * 1e-3
    if a.memory_mb is not None:
        if not (a.memory_mb >= 1 and a.memory_mb < 1 << 30):
            raise ConfigError(f"--memory-mb must be at least 1, got {a.memory_mb}")
        kwargs["memory_bytes"] = int(a.memory_mb * 2**20)
    with _progress.progress(f"import {fmt}", None) as up:
        with staged_folder(a.out, a.force, whole=True) as tmp:
            import_source(a.source, tmp, format=fmt, progress=up, **kwargs)
    from ..store.cube import open_cube

    cube = open_cube(a.out)
    print(f"cube {a.out}: {cube.n_views} views × {cube.n_lights} lights × {cube.rows}×{cube.cols} texels "
          f"(from {cube.attrs.get('source_format', fmt)})")
    return 0


def _cmd_export_exr(a) -> int:
    from ..store.export import export_exr

    with _progress.progress("export exr", None) as up:
        with staged_folder(a.out, a.force) as tmp:
            paths = export_exr(a.cube, tmp, views=a.views, lights=a.lights, precision=a.precision, progress=up)
    paths = [Path(a.out) / Path(p).name for p in paths]
    emit(a, {"out": a.out, "format": "exr", "precision": a.precision, "images": len(paths), "files": paths},
         f"wrote {len(paths)} EXR images into {a.out}")
    return 0


def _cmd_export_ubo2014(a) -> int:
    from ..processing.formats.ubo2014_write import export_fit_ubo2014

    with staged_file(a.out, a.force) as tmp:
        export_fit_ubo2014(a.fit, tmp, scalar=a.scalar)
    out = Path(a.out)
    size = out.stat().st_size
    emit(a, {"out": out, "format": "ubo2014", "scalar": a.scalar, "bytes": size},
         f"wrote {out} (UBO2014 DFMF, {a.scalar} scalars, {size} bytes)")
    return 0


def _cmd_export_web(a) -> int:
    from ..viewer.web import export_web

    with _progress.progress("export web", None) as up:
        with staged_folder(a.out, a.force) as tmp:
            meta = export_web(a.fit, tmp, single_file=a.single_file, cube_path=a.cube, progress=up)
    total = sum(meta["files"].values())
    emit(a, {"out": a.out, "format": "web", "name": meta["name"], "describe": meta["describe"],
             "files": meta["files"], "bytes": total, "data_bytes": meta["data_bytes"],
             "float16_bytes": meta["float16_bytes"]},
         f"wrote {a.out}/index.html ({', '.join(f'{k} {v} bytes' for k, v in meta['files'].items())}; "
         f"material data {meta['data_bytes']} bytes = {meta['data_bytes'] / meta['float16_bytes']:.2f}× the fit's "
         f"float16 size, {total} bytes in all) — {meta['name']}: {meta['describe']}")
    return 0
