"""Import and export speed against plain baselines measured in the same run.

    python benchmarks/bench_import.py [--smoke] [--out DIR]

- UBO2003: images per second of ``import_ubo2003`` (zip → cube) against the
  bare decode loop it contains (zip read + OpenCV JPEG decode + sRGB LUT,
  no cube), and the traced peak allocation against one view block + chunk.
- UBO2014 DFMF: texel-directions per second of ``import_ubo2014`` against
  one in-memory float32 product U·SxVᵀ per channel (no cube).
- Export: EXR images per second of ``export_exr`` against writing the same
  images with ``btfkit.store.exr.write_exr_rgb`` from an in-memory array.

Prints one table; the ratio column is importer time / baseline time.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def bench_ubo2003(work: Path, n_views: int, size: int):
    import cv2

    from btfkit.geometry import bonn81, dome_rings
    from btfkit.processing.formats.ubo2003 import import_ubo2003, srgb_to_linear_lut, write_ubo2003

    dirs = bonn81() if n_views == 81 else dome_rings("d", ((0.0, 1), (15.0, n_views - 1)))
    deg = np.rad2deg(np.stack([dirs.theta, dirs.phi], -1))
    rng = np.random.default_rng(0)
    base = rng.integers(0, 250, size=(size, size, 3), dtype=np.uint8)
    codes = np.broadcast_to(base, (n_views, n_views, size, size, 3))
    src = write_ubo2003(work / "u.zip", codes, deg, deg, as_zip=True)
    lut = srgb_to_linear_lut()

    def decode_only():
        with zipfile.ZipFile(src) as z:
            for name in z.namelist():
                img = cv2.imdecode(np.frombuffer(z.read(name), np.uint8), cv2.IMREAD_COLOR_RGB)
                lut[img]

    t_base, _ = timed(decode_only)
    tracemalloc.start()
    t_imp, _ = timed(lambda: import_ubo2003(src, work / "u.zarr", memory_bytes=64 << 20))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    n = n_views * n_views
    return ("UBO2003 import", f"{n} images {size}²", n / t_imp, "images/s", t_imp / t_base, f"peak {peak / 2**20:.0f} MiB")


def bench_dfmf(work: Path, n_dirs: int, size: int, k: int):
    from btfkit.processing.formats.ubo2014 import import_ubo2014
    from btfkit.processing.formats.ubo2014_write import write_dfmf

    rng = np.random.default_rng(1)
    views = np.stack([rng.uniform(0, 1.3, n_dirs), rng.uniform(-3, 3, n_dirs)], -1)
    U = [rng.normal(size=(n_dirs * n_dirs, k)).astype(np.float16) for _ in range(3)]
    S = [rng.normal(size=(size * size, k)).astype(np.float16) for _ in range(3)]
    f = write_dfmf(work / "m.btf", U, S, views, views, size, size, scalar_size=2)
    t_base, _ = timed(lambda: [u.astype(np.float32) @ s.astype(np.float32).T for u, s in zip(U, S)])
    t_imp, cube = timed(lambda: import_ubo2014(f, work / "m.zarr"))
    n = n_dirs * n_dirs * size * size
    return ("UBO2014 DFMF import", f"{n_dirs}²×{size}² k={k}", n / t_imp / 1e6, "M values/s", t_imp / t_base, ""), cube


def bench_export(work: Path, cube, n_images: int):
    from btfkit.store.exr import write_exr_rgb
    from btfkit.store.export import export_exr

    lights = list(range(min(cube.n_lights, n_images)))
    t_exp, paths = timed(lambda: export_exr(cube, work / "exr", views=[0], lights=lights))
    imgs = np.asarray(cube.data[0, lights])

    def plain():
        for i, img in enumerate(imgs):
            write_exr_rgb(work / "plain" / f"{i}.exr", img)

    t_base, _ = timed(plain)
    return ("EXR export", f"{len(paths)} images {cube.rows}²", len(paths) / t_exp, "images/s", t_exp / t_base, "")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes (seconds)")
    p.add_argument("--out", default=None, help="work folder (default: a temporary one)")
    a = p.parse_args(argv)
    views, size, dirs, dsize, k = (7, 16, 7, 16, 4) if a.smoke else (81, 64, 31, 64, 16)
    with tempfile.TemporaryDirectory(dir=a.out) as tmp:
        work = Path(tmp)
        rows = [bench_ubo2003(work, views, size)]
        row, cube = bench_dfmf(work, dirs, dsize, k)
        rows += [row, bench_export(work, cube, 8 if a.smoke else 64)]
    print(f"{'benchmark':<22}{'size':<22}{'rate':>12} {'unit':<12}{'÷ baseline':>11}  note")
    for name, what, rate, unit, ratio, note in rows:
        print(f"{name:<22}{what:<22}{rate:>12.1f} {unit:<12}{ratio:>10.2f}×  {note}")


if __name__ == "__main__":
    main()
