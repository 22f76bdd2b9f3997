"""``btfkit import`` and ``btfkit export``: Bonn BTF databases in; OpenEXR images (a cube), a UBO2014 DFMF
file (a factorized fit) or a WebGL2 page (any fit, ``export web``) out."""

from __future__ import annotations

import argparse

from .. import progress as _progress

__all__ = ["register", "parse_indices"]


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
    i.set_defaults(run=_cmd_import)

    e = sub.add_parser(
        "export", help="export a cube as OpenEXR images per (view, light), or a factorized fit as a UBO2014 DFMF .btf",
        description="btfkit export CUBE --out DIR [--format exr]  |  btfkit export FIT --out FILE.btf [--format ubo2014]"
                    "  |  btfkit export web FIT --out DIR [--single-file]. "
                    "A fit folder (one with params.zarr) exports as ubo2014 by default, anything else as exr; "
                    "'web' writes a self-contained WebGL2 viewer page of the fit.")
    e.add_argument("source", metavar="CUBE|FIT", nargs="+",
                   help="cube folder, or fit folder (factorized, one cluster); 'web FIT' for the browser page")
    e.add_argument("--out", required=True, help="output folder (exr) or .btf file (ubo2014)")
    e.add_argument("--format", choices=["exr", "ubo2014"], default=None,
                   help="exr: one OpenEXR image per (view, light) of a cube; ubo2014: a factorized fit as one DFMF "
                        ".btf file (default: ubo2014 for a fit folder, exr otherwise)")
    e.add_argument("--views", type=parse_indices, default=None, help="exr: view indices, e.g. 0,3,5-8 (default all)")
    e.add_argument("--lights", type=parse_indices, default=None, help="exr: light indices (default all)")
    e.add_argument("--precision", choices=["half", "float"], default=None, help="exr: channel type (default half)")
    e.add_argument("--scalar", choices=["half", "float"], default=None,
                   help="ubo2014: stored scalar, half (2 bytes, default) or float (4 bytes)")
    e.add_argument("--single-file", action="store_true",
                   help="web: everything in one index.html (default: index.html, material.js, material.json)")
    e.add_argument("--cube", default=None, help="web: the fitted cube, for a residual's direction tables "
                   "(default: the fit's own tables or source cube)")
    e.set_defaults(run=_cmd_export)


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
        cube = import_source(a.source, a.out, format=fmt, progress=up, **kwargs)
    print(f"cube {a.out}: {cube.n_views} views × {cube.n_lights} lights × {cube.rows}×{cube.cols} texels "
          f"(from {cube.attrs.get('source_format', fmt)})")
    return 0


def _cmd_export(a) -> int:
    from pathlib import Path

    from ..errors import ConfigError

    if a.source[0] == "web":
        return _cmd_export_web(a)
    if len(a.source) != 1:
        raise ConfigError(f"export takes one CUBE or FIT, got {' '.join(a.source)!r} (or 'web FIT')")
    if a.single_file or a.cube is not None:
        raise ConfigError("--single-file and --cube apply to 'btfkit export web FIT'")
    a.source = a.source[0]
    fmt = a.format or ("ubo2014" if (Path(a.source) / "params.zarr").exists() else "exr")
    if fmt == "ubo2014":
        from ..processing.formats.ubo2014_write import export_fit_ubo2014

        given = [f"--{n}" for n in ("views", "lights", "precision") if getattr(a, n) is not None]
        if given:
            raise ConfigError(f"{' and '.join(given)} apply to --format exr; a DFMF file holds every direction "
                              "(use --scalar for its precision)")
        out = export_fit_ubo2014(a.source, a.out, scalar=a.scalar or "half")
        print(f"wrote {out} (UBO2014 DFMF, {a.scalar or 'half'} scalars, {out.stat().st_size} bytes)")
        return 0
    if a.scalar is not None:
        raise ConfigError("--scalar applies to --format ubo2014 (a fit); use --precision for exr images")
    from ..store.export import export_exr

    with _progress.progress("export", None) as up:
        paths = export_exr(a.source, a.out, views=a.views, lights=a.lights, precision=a.precision or "half",
                           progress=up)
    print(f"wrote {len(paths)} EXR images into {a.out}")
    return 0


def _cmd_export_web(a) -> int:
    from ..errors import ConfigError
    from ..viewer.web import export_web

    if len(a.source) != 2:
        raise ConfigError("export web takes one fit folder: btfkit export web FIT --out DIR")
    given = [f"--{n}" for n in ("format", "views", "lights", "precision", "scalar") if getattr(a, n) is not None]
    if given:
        raise ConfigError(f"{' and '.join(given)}: not options of export web (it takes --out, --single-file, --cube)")
    with _progress.progress("export web", None) as up:
        meta = export_web(a.source[1], a.out, single_file=a.single_file, cube_path=a.cube, progress=up)
    total = sum(meta["files"].values())
    print(f"wrote {a.out}/index.html ({', '.join(f'{k} {v} bytes' for k, v in meta['files'].items())}; "
          f"material data {meta['data_bytes']} bytes = {meta['data_bytes'] / meta['float16_bytes']:.2f}× the fit's "
          f"float16 size, {total} bytes in all) — {meta['name']}: {meta['describe']}")
    return 0
