"""Frames per second of the material shader against resolution and lights.

One fitted-looking material (3 lobes, rank-4 residual over Bonn 81) on a
sphere, drawn offscreen on one context by the full material shader and, as
the baseline, by a plain textured shader (diffuse map, Lambert term) on the
same mesh, lights and context.  Each frame ends with ctx.finish(), so the
time is the GPU's (Mesa llvmpipe on a machine without one).

    python benchmarks/bench_viewer.py [--smoke] [--frames N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from btfkit.geometry import bonn81
from btfkit.reflectance import LafortuneParams
from btfkit.viewer.gl import create_context
from btfkit.viewer.material import Material, Residual
from btfkit.viewer.mesh import sphere_mesh
from btfkit.viewer.residual import build_lookup
from btfkit.viewer.scene import Light, MeshRenderer, orbit_camera


def material(seed: int = 0, rows: int = 64, cols: int = 64) -> Material:
    rng = np.random.default_rng(seed)
    c = np.broadcast_to(np.array([[-1.0, -1.0, 1.0], [-0.9, -0.6, 0.9], [0.7, 0.7, 0.7]]), (rows, cols, 3, 3))
    p = LafortuneParams(rng.uniform(0, 0.5, (rows, cols, 3)), rng.uniform(0, 1, (rows, cols, 3)), c.copy(),
                        rng.uniform(5, 200, (rows, cols, 3)))
    d = bonn81().vectors
    lookup = build_lookup(d)
    res = Residual(rng.normal(0, 0.01, (rows, cols, 3, 4)), rng.normal(0, 0.1, (4, 81, 81)), lookup, lookup)
    return Material(p, 1e-4, True, res)


def fps(ctx, mat, mesh, size, n_lights, shader, frames) -> float:
    lights = [Light.distant(np.deg2rad(20 + 40 * i / max(n_lights, 1)), 2 * np.pi * i / max(n_lights, 1))
              for i in range(n_lights)]
    with MeshRenderer(ctx, mat, mesh, size, shader=shader) as r:
        cam = orbit_camera(mesh.radius, view_theta=0.8, view_phi=0.3, size=size)
        r.draw(cam, lights)
        ctx.finish()  # warm-up: shader compilation, uploads
        t = time.perf_counter()
        for _ in range(frames):
            r.draw(cam, lights)
        ctx.finish()
        return frames / (time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, a few frames (seconds)")
    ap.add_argument("--frames", type=int, default=None)
    a = ap.parse_args(argv)
    sizes = [(64, 64), (128, 128)] if a.smoke else [(256, 256), (512, 512), (1024, 1024)]
    light_counts = [1, 4] if a.smoke else [1, 2, 4, 8]
    frames = a.frames or (3 if a.smoke else 20)
    ctx = create_context()
    mat = material(rows=16 if a.smoke else 64, cols=16 if a.smoke else 64)
    mesh = sphere_mesh(mat.tile_size_m[0] / (2 * np.pi), 32 if a.smoke else 64)
    print(f"viewer FPS on {ctx.info['GL_RENDERER']} ({frames} frames each; baseline: plain textured shader)")
    print(f"{'size':>11} {'lights':>6} {'material fps':>13} {'plain fps':>10} {'ratio':>7}")
    print("-" * 51)
    for size in sizes:
        for n in light_counts:
            full = fps(ctx, mat, mesh, size, n, "mesh", frames)
            plain = fps(ctx, mat, mesh, size, n, "plain", frames)
            print(f"{size[0]:>5}×{size[1]:<5} {n:>6} {full:>13.1f} {plain:>10.1f} {full / plain:>7.3f}")
    ctx.release()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
