"""Frame rate of the material shader against a plain textured shader, on the
desktop (moderngl, EGL) and in the browser (the exported page in headless
Chromium, software WebGL2), and where the material's time goes.

Two materials, both shaped like a fit of the simulated sample: three bands
(matte, glossy, brushed) with smoothly varying albedo (±20 %) and exponents
(±1 %, a fit's scatter), so that the lobes blend by value along the bands'
borders only.  "demo" is what ``btfkit demo`` fits (one Lafortune lobe
per texel, no residual); "full" has three lobes per texel and a rank-4
basis over Bonn 81 (a hybrid or residual fit).  It is drawn on a sphere under 1 … 8
distant lights.  The baseline is shaders/plain.frag — the diffuse map and a
Lambert term under the same lights — on the same mesh, lights and context
(the same page in the browser), so every figure is a ratio measured in one
run: material fps / plain fps.  Each figure is the best of ``--repeats``
runs of ``--frames`` frames, each run ending in ctx.finish() (a pixel read
in the page), so the time is the GPU's (Mesa llvmpipe or SwiftShader on a
machine without one).

The breakdown draws the full material without parts of it — the diffuse
term alone, the lobes, the basis — at 256² under 1 and 8 lights.

    python benchmarks/bench_viewer.py [--smoke] [--frames N] [--sizes 256,512] [--lights 1,8]
        [--no-breakdown] [--no-browser]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from btfkit.geometry import bonn81
from btfkit.reflectance import LafortuneParams
from btfkit.viewer.gl import create_context
from btfkit.viewer.material import Material, Residual
from btfkit.viewer.mesh import sphere_mesh
from btfkit.viewer.residual import build_lookup
from btfkit.viewer.scene import Light, MeshRenderer, orbit_camera

# per band: lobes (C, n) and the lobes' ρ_s
_BANDS = (
    ([(-1.0, -1.0, 1.0, 2.0), (-0.5, -0.5, 0.6, 1.0), (0.4, 0.4, 0.5, 3.0)], 0.02),
    ([(-1.0, -1.0, 1.0, 300.0), (-0.98, -0.98, 0.98, 60.0), (0.5, 0.5, 0.6, 4.0)], 20.0),
    ([(-1.0, -0.3, 1.0, 30.0), (-0.6, -0.2, 0.7, 8.0), (0.3, 0.3, 0.4, 2.0)], 2.0),
)


def material(seed: int = 0, rows: int = 64, cols: int = 64, lobes: int = 3, basis: bool = True) -> Material:
    """The benchmark's material: the first ``lobes`` (0 … 3) lobes of each
    band, with the rank-4 basis or without."""
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[:rows, :cols] / max(rows, cols)
    wave = np.sin(2 * np.pi * (2 * r + c))[..., None]  # smooth variation: ±20 % albedo, ±1 % exponents
    band = (3 * np.arange(cols)) // cols
    rho_d = np.broadcast_to([0.14, 0.10, 0.07], (rows, cols, 3)) * (1 + 0.2 * wave)
    lobe = np.array([[l[:3] for l in _BANDS[b][0]] for b in band])  # (cols, 3, 3)
    n = np.array([[l[3] for l in _BANDS[b][0]] for b in band])[None] * (1 + 0.01 * wave)
    rho_s = np.broadcast_to(np.array([_BANDS[b][1] for b in band])[None, :, None], (rows, cols, 3))
    k = int(lobes)
    p = LafortuneParams(rho_d, rho_s.copy(), np.broadcast_to(lobe, (rows, cols, 3, 3))[..., :k, :].copy(),
                        n[..., :k].copy())
    res = None
    if basis:
        lookup = build_lookup(bonn81().vectors)
        res = Residual(0.01 * (1 + r[..., None, None]) * rng.normal(0, 1, (1, 1, 3, 4)),
                       rng.normal(0, 0.1, (4, 81, 81)), lookup, lookup)
    return Material(p, 1e-4, True, res)


def lights(n: int) -> list[Light]:
    return [Light.distant(np.deg2rad(20 + 40 * i / max(n, 1)), 2 * np.pi * i / max(n, 1)) for i in range(n)]


def desktop_ms(ctx, mat, mesh, size, n_lights, shader, frames, repeats) -> tuple[float, float]:
    """Best (wall, CPU) milliseconds per frame of ``repeats`` runs; CPU: the
    process's time over all its threads (llvmpipe's rasteriser threads),
    which other work on a shared machine disturbs less than the wall clock."""
    with MeshRenderer(ctx, mat, mesh, size, shader=shader) as r:
        cam = orbit_camera(mesh.radius, view_theta=0.8, view_phi=0.3, size=size)
        r.draw(cam, lights(n_lights))
        ctx.finish()  # warm-up: shader compilation, uploads
        wall = cpu = np.inf
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            for _ in range(frames):
                r.draw(cam, lights(n_lights))
            ctx.finish()
            wall = min(wall, (time.perf_counter() - t) / frames * 1e3)
            cpu = min(cpu, (time.process_time() - c) / frames * 1e3)
        return wall, cpu


def browser_ratios(mat, sizes, light_counts, frames, repeats):
    """{(size, lights): (material ms, plain ms)} of the exported page in
    headless Chromium, or None (with the reason printed) without one."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("browser: playwright is not installed; skipped")
        return None
    if chromium is None:
        print("browser: Debian chromium is not installed; skipped")
        return None
    from btfkit.viewer.web import export_material

    out = {}
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        export_material(mat, Path(tmp) / "page")
        browser = p.chromium.launch(executable_path=chromium, headless=True,
                                    args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        page = browser.new_page(viewport={"width": 1100, "height": 1100})
        page.goto((Path(tmp) / "page" / "index.html").as_uri() + "?bare&mesh=sphere&view=46,17")
        page.wait_for_function("window.btfkit && (window.btfkit.ready || window.btfkit.error)", timeout=60000)
        if page.evaluate("window.btfkit.error || null"):
            print(f"browser: the page failed: {page.evaluate('window.btfkit.error')}")
            return None
        renderer = page.evaluate("(() => { const gl = document.getElementById('view').getContext('webgl2');"
                                 " const e = gl.getExtension('WEBGL_debug_renderer_info');"
                                 " return e ? gl.getParameter(e.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER); })()")
        for size in sizes:
            for n in light_counts:
                dirs = [[20 + 40 * i / n, 360 * i / n] for i in range(n)]
                page.evaluate(f"btfkit.setSize({size[0]}, {size[1]}); btfkit.setLights({dirs})")
                best = None
                for _ in range(repeats):
                    t = page.evaluate(f"btfkit.frameTimes({frames})")
                    best = (t["material"], t["plain"]) if best is None else (min(best[0], t["material"]),
                                                                               min(best[1], t["plain"]))
                out[size, n] = best
        browser.close()
    return renderer, out


def _row(size, n, plain, results) -> str:
    """One table row: the plain shader's fps, then per material its fps,
    ratio of frame rates and (desktop) ratio of CPU times."""
    line = f"{size[0]:>5}×{size[1]:<5} {n:>6} {1e3 / plain[0]:>10.1f}"
    for full in results:
        line += f" {1e3 / full[0]:>9.1f} {plain[0] / full[0]:>7.3f}"
        if len(full) > 1:
            line += f" {plain[1] / full[1]:>7.3f}"
    return line


def _header(names, cpu: bool) -> str:
    cols = "".join(f" {name + ' fps':>9} {'ratio':>7}" + (f" {'CPU':>7}" if cpu else "") for name in names)
    return f"{'size':>11} {'lights':>6} {'plain fps':>10}" + cols


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, a few frames (seconds)")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--no-browser", action="store_true", help="the desktop only")
    ap.add_argument("--sizes", default=None, help="comma-separated square sizes (default 256,512,1024)")
    ap.add_argument("--lights", default=None, help="comma-separated light counts (default 1,2,4,8)")
    ap.add_argument("--no-breakdown", action="store_true", help="leave out where the full material's time goes")
    a = ap.parse_args(argv)
    sizes = [(64, 64), (128, 128)] if a.smoke else [(256, 256), (512, 512), (1024, 1024)]
    if a.sizes:
        sizes = [(int(v), int(v)) for v in a.sizes.split(",")]
    light_counts = [1, 4] if a.smoke else [1, 2, 4, 8]
    if a.lights:
        light_counts = [int(v) for v in a.lights.split(",")]
    frames = a.frames or (3 if a.smoke else 10)
    repeats = a.repeats or (1 if a.smoke else 3)
    side = 16 if a.smoke else 64
    ctx = create_context()
    mat = material(rows=side, cols=side)
    mats = {"demo": material(rows=side, cols=side, lobes=1, basis=False), "full": mat}
    mesh = sphere_mesh(mat.tile_size_m[0] / (2 * np.pi), 32 if a.smoke else 64)
    print(f"desktop: {ctx.info['GL_RENDERER']} (best of {repeats} × {frames} frames; baseline: plain textured shader;"
          " per material: fps, ratio of frame rates, ratio of CPU times)")
    header = _header(mats, cpu=True)
    print(header + "\n" + "-" * len(header))
    for size in sizes:
        for n in light_counts:
            plain = desktop_ms(ctx, mat, mesh, size, n, "plain", frames, repeats)
            got = [desktop_ms(ctx, m, mesh, size, n, "mesh", frames, repeats) for m in mats.values()]
            print(_row(size, n, plain, got))
    size = sizes[0]
    parts = {} if a.no_breakdown else {"diffuse only": material(rows=side, cols=side, lobes=0, basis=False),
             "one lobe": mats["demo"], "lobes": material(rows=side, cols=side, basis=False),
             "basis": material(rows=side, cols=side, lobes=0), "lobes + basis": mat}
    if parts:
        print(f"\nwhere the full material's time goes at {size[0]}×{size[1]} (CPU ms per frame, and the plain"
              " shader's / it)")
    for n in (1, light_counts[-1]) if parts else ():
        plain = desktop_ms(ctx, mat, mesh, size, n, "plain", frames, repeats)[1]
        cells = [f"plain {plain:.1f}"]
        for name, m in parts.items():
            t = desktop_ms(ctx, m, mesh, size, n, "mesh", frames, repeats)[1]
            cells.append(f"{name} {t:.1f} ({plain / t:.3f})")
        print(f"  {n} light{'s' if n > 1 else ''}: " + ", ".join(cells))
    ctx.release()
    if not a.no_browser:
        got = {name: browser_ratios(m, sizes[:2], light_counts, frames, repeats) for name, m in mats.items()}
        if all(g is not None for g in got.values()):
            renderer = next(iter(got.values()))[0]
            print(f"\nbrowser: headless Chromium, {renderer} (the exported pages; same materials, mesh and lights;"
                  " each ratio against the plain shader on its own page; plain fps: the demo page's)")
            header = _header(mats, cpu=False)
            print(header + "\n" + "-" * len(header))
            first = next(iter(got.values()))[1]
            for (size, n), (_, plain) in first.items():
                line = f"{size[0]:>5}×{size[1]:<5} {n:>6} {1e3 / plain:>10.1f}"
                for g in got.values():
                    full, own = g[1][size, n]
                    line += f" {1e3 / full:>9.1f} {own / full:>7.3f}"
                print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
