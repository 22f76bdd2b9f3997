"""Images, image sequences and videos of rendered materials.

A turntable turns the mesh once about the world z axis under fixed lights
and camera; a light sweep moves one distant light around the azimuth at a
fixed elevation.  Frames are numbered PNG or EXR files; when ``ffmpeg`` is
on the PATH they are also encoded as an H.264 MP4 (skipped otherwise).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..store.exr import write_exr_rgb
from .render import save_png
from .scene import Light, MeshRenderer, orbit_camera, turntable

__all__ = ["save_image", "render_sequence", "encode_video"]


def save_image(path, linear_rgb, exposure: float | str = 1.0, tonemap: str = "none",
               white: float | None = None) -> float:
    """``.png``: 8-bit sRGB (:func:`save_png`, with ``exposure`` a number or
    "auto", ``tonemap`` and ``white``); ``.exr``: linear half-float RGB of
    exposure·image (scene-referred, for compositing: never tone mapped, and
    "auto" is 1).  Returns the exposure used."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        from .tonemap import resolve_exposure

        exposure = resolve_exposure(exposure, linear_rgb)
        save_png(path, linear_rgb, exposure, tonemap, white)
        return exposure
    elif suffix == ".exr":
        exposure = 1.0 if exposure == "auto" else float(exposure)
        rgb = np.asarray(linear_rgb, dtype=np.float32) * np.float32(exposure)
        if np.isnan(rgb).any():
            raise DataError(f"{path}: image has NaN pixels")
        write_exr_rgb(path, np.ascontiguousarray(rgb), precision="half")
        return exposure
    raise ConfigError(f"{path}: output must end in .png or .exr")


def render_sequence(ctx, material, mesh, out_dir, *, kind: str, frames: int, view_theta: float, view_phi: float,
                    lights, size=(256, 256), exposure: float | str = 1.0, ambient=0.0, tiling: float = 1.0,
                    fmt: str = "png", tonemap: str = "none") -> list[Path]:
    """Write ``frames`` images ``frame_0000.png`` … into ``out_dir``.

    ``kind`` "turntable": the mesh turns by 2π·i/frames about z under
    ``lights``; "light-sweep": the first light (distant, its elevation kept)
    moves to azimuth φ₀ + 2π·i/frames.  One exposure and one tone curve
    for all frames (no flicker): ``exposure`` "auto" meters all frames
    together, and the filmic shoulder keeps the brightest channel of any
    frame below code 255; ``tonemap`` as :func:`save_image`.
    """
    from .tonemap import brightest, resolve_exposure

    if kind not in ("turntable", "light-sweep"):
        raise ConfigError(f"sequence kind {kind!r}: turntable or light-sweep")
    if frames < 1:
        raise ConfigError(f"frames: {frames!r}, must be ≥ 1")
    if fmt not in ("png", "exr"):
        raise ConfigError(f"frame format {fmt!r}: png or exr")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    camera = orbit_camera(mesh.radius, view_theta=view_theta, view_phi=view_phi, size=size)
    lights = list(lights)
    paths, images = [], []
    with MeshRenderer(ctx, material, mesh, size) as r:
        r.set_uniforms(tiling=tiling, exposure=1.0, ambient=ambient)
        for i in range(frames):
            step = 2 * np.pi * i / frames
            model, frame_lights = None, lights
            if kind == "turntable":
                model = turntable(step)
            else:
                first = np.asarray(lights[0].vector, dtype=np.float64)
                theta = float(np.arccos(np.clip(first[2] / np.linalg.norm(first), -1, 1)))
                phi = float(np.arctan2(first[1], first[0])) + step
                frame_lights = [Light.distant(theta, phi, lights[0].power)] + lights[1:]
            images.append(r.render(camera, frame_lights, model=model))
    if exposure == "auto" and fmt == "png":
        exposure = resolve_exposure("auto", np.concatenate(images))
    white = (1.0 if exposure == "auto" else float(exposure)) * max(brightest(im) for im in images)
    for i, image in enumerate(images):
        paths.append(out / f"frame_{i:04d}.{fmt}")
        save_image(paths[-1], image, exposure, tonemap, white)
    return paths


def encode_video(frames_dir, output, *, fps: int = 24) -> Path | None:
    """Encode ``frames_dir/frame_%04d.png`` with ffmpeg (libx264, yuv420p);
    returns the video's path, or None when ffmpeg is not on the PATH."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        return None
    output = Path(output)
    cmd = [ffmpeg, "-y", "-loglevel", "error", "-framerate", str(int(fps)), "-i",
           str(Path(frames_dir) / "frame_%04d.png"), "-c:v", "libx264", "-pix_fmt", "yuv420p",
           "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(output)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise DataError(f"{output}: ffmpeg failed: {done.stderr.strip()[-500:]}")
    return output
