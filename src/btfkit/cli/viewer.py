"""``btfkit render`` (offscreen images and sequences) and ``btfkit view``."""

from __future__ import annotations

import argparse

from .overwrite import add_force, staged_file, staged_folder

__all__ = ["register", "parse_angles", "parse_size"]


def parse_angles(text: str) -> tuple[float, float]:
    """``THETA,PHI`` in degrees."""
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected THETA,PHI in degrees, got {text!r}") from None
    return a, b


def parse_size(text: str) -> tuple[int, int]:
    """``WxH`` (or ``W×H``) in pixels, 1…16384 each."""
    try:
        w, h = (int(x) for x in text.lower().replace("×", "x").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from None
    if not (0 < w <= 16384 and 0 < h <= 16384):
        raise argparse.ArgumentTypeError(f"size {text!r} out of range")
    return w, h


def _common(p) -> None:
    p.add_argument("fit", help="fit folder")
    p.add_argument("--cube", default=None, help="the fitted cube (direction tables of the residual; "
                   "default: the fit's source cube)")
    p.add_argument("--mesh", default="plane", help="plane, sphere, cylinder or FILE.obj (default: plane)")
    p.add_argument("--light", type=parse_angles, action="append", default=None, metavar="THETA,PHI",
                   help="a distant light in degrees, repeatable (default: 30,180)")
    p.add_argument("--view", type=parse_angles, default=(30.0, 0.0), metavar="THETA,PHI", help="view in degrees")
    p.add_argument("--exposure", type=_exposure, default=None, metavar="F|auto",
                   help="linear scale before display; 'auto' (default) maps the lit pixels' log-average "
                        "luminance to mid grey, lowered so that no highlight clips")
    p.add_argument("--ambient", type=float, default=0.0, help="uniform environment radiance")
    p.add_argument("--tiling", type=float, default=1.0, help="copies of the map per its physical size")
    p.add_argument("--tiles", type=float, default=1.0, help="mesh size in map tiles (plane side, sphere circumference)")
    p.add_argument("--tonemap", choices=["filmic", "none"], default="filmic",
                   help="PNG and window: roll highlights off with the ACES filmic curve (default) or none (linear, "
                        "clipped); EXR is always linear")


def register(sub) -> None:
    r = sub.add_parser("render", help="render a fit offscreen (EGL) to PNG/EXR, or a turntable / light sweep")
    _common(r)
    r.add_argument("-o", "--output", required=True, help="out.png or out.exr; with --sequence a folder")
    r.add_argument("--size", type=parse_size, default=(512, 512), help="WxH pixels")
    r.add_argument("--sequence", choices=["turntable", "light-sweep"], default=None,
                   help="render a sequence of frames instead of one image")
    r.add_argument("--frames", type=int, default=36, help="frames of a --sequence (default 36)")
    r.add_argument("--format", choices=["png", "exr"], default="png", help="sequence frame format")
    r.add_argument("--video", action="store_true", help="also encode OUTPUT/video.mp4 when ffmpeg is on the PATH")
    add_force(r, "an image (or a sequence's frame)")
    r.set_defaults(run=run_render)
    v = sub.add_parser("view", help="interactive viewer (needs a display)")
    _common(v)
    v.add_argument("--size", type=parse_size, default=(1024, 640), help="window WxH")
    v.add_argument("--material", action="append", default=[], metavar="FIT",
                   help="further fit folders to switch between (keys 1-9)")
    v.add_argument("--frames", type=int, default=None, help="close after this many frames (scripts, tests)")
    v.add_argument("--screenshot", default=None, help="write the last frame to this PNG")
    v.add_argument("--force", action="store_true",
                   help="replace a --screenshot file that is there (refused without it, before the window opens)")
    v.set_defaults(run=run_view)


def _exposure(text: str):
    import argparse
    import math

    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number or 'auto', got {text!r}")
    return v


def _scene(a):
    import numpy as np

    from ..viewer.material import load_material
    from ..viewer.mesh import mesh_by_name
    from ..viewer.scene import Light

    material = load_material(a.fit, a.cube)
    mesh = mesh_by_name(a.mesh, material.tile_size_m, a.tiles)
    lights = [Light.distant(np.deg2rad(t), np.deg2rad(p)) for t, p in (a.light or [(30.0, 180.0)])]
    return material, mesh, lights, np.deg2rad(a.view[0]), np.deg2rad(a.view[1])


def run_render(a) -> int:
    from pathlib import Path

    from ..viewer.gl import create_context
    from ..viewer.output import encode_video, render_sequence, save_image
    from ..viewer.scene import render_mesh

    material, mesh, lights, vt, vp = _scene(a)
    exposure = "auto" if a.exposure is None else a.exposure
    ctx = create_context()
    try:
        if a.sequence:
            with staged_folder(a.output, a.force) as tmp:
                paths = render_sequence(ctx, material, mesh, tmp, kind=a.sequence, frames=a.frames,
                                        view_theta=vt, view_phi=vp, lights=lights, size=a.size, exposure=exposure,
                                        ambient=a.ambient, tiling=a.tiling, fmt=a.format, tonemap=a.tonemap)
            print(f"wrote {len(paths)} frames to {a.output} — {material.name}: {material.describe()}")
            if a.video:
                if a.format != "png":
                    print("video: needs --format png; skipped")
                else:
                    video = encode_video(a.output, Path(a.output) / "video.mp4")
                    print(f"wrote {video}" if video else "video: ffmpeg is not on the PATH; skipped")
        else:
            img = render_mesh(material, mesh, lights, view_theta=vt, view_phi=vp, size=a.size,
                              ambient=a.ambient, tiling=a.tiling, ctx=ctx)
            with staged_file(a.output, a.force) as tmp:
                used = save_image(tmp, img, exposure=exposure, tonemap=a.tonemap)
            how = "" if str(a.output).lower().endswith(".exr") else f" (exposure {used:.3g}, tone map {a.tonemap})"
            print(f"wrote {a.output}{how} — {material.name}: {material.describe()}")
    finally:
        ctx.release()
    return 0


def run_view(a) -> int:
    from ..viewer.app import ViewerParams, run_viewer

    from pathlib import Path

    from .overwrite import refusal

    if a.screenshot and Path(a.screenshot).exists() and not a.force:
        raise refusal(a.screenshot, "holds an earlier screenshot")
    exposure = "auto" if a.exposure is None else a.exposure
    return run_viewer(ViewerParams(
        fit=a.fit, materials=tuple(a.material), cube=a.cube, mesh=a.mesh, tiles=a.tiles, size=tuple(a.size),
        view_deg=tuple(a.view), lights_deg=tuple(tuple(l) for l in (a.light or [(30.0, 180.0)])),
        exposure=exposure, tonemap=a.tonemap, ambient=a.ambient, tiling=a.tiling, frames=a.frames,
        screenshot=a.screenshot))
