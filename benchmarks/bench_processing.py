"""Processing speed, memory and HDR quality against baselines measured in the same run.

    python benchmarks/bench_processing.py [--smoke]

Speed (images per second, ratio = btfkit time / baseline time):
- raw decode: ``decode_raw`` (half-size CFA binning) vs rawpy's own
  ``postprocess`` (half_size, linear, no auto-brightening);
- HDR merge of 3 brackets: ``merge_brackets`` vs OpenCV's ``MergeDebevec``;
- rectification: ``sample_channels_at`` (per-CFA-site bilinear) vs one plain
  ``cv2.remap`` of the RGB image at the same positions;
- cube build memory: traced peak of streaming V×L images into a cube
  (``create_cube``) against the cube's size.

HDR quality on the same simulated brackets (shot + read noise, 4 stops
apart, a ramp of rates over 5 decades): relative bias and noise of the
merged rate, for btfkit with 1…3 brackets, and for OpenCV's MergeDebevec and
MergeRobertson given the same data quantised to 8 bits with a linear response
(OpenCV merges 8-bit images only).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np


def timed(fn, repeat=1):
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = fn()
    return (time.perf_counter() - t0) / repeat, out


def bench_decode(work: Path, w: int, h: int, n: int):
    import rawpy

    from btfkit.processing.raw import decode_raw
    from btfkit.rig.sim.dng import write_dng
    from btfkit.rig.sim.sensor import SensorModel, expose

    s = SensorModel(width=w, height=h)
    rng = np.random.default_rng(0)
    paths = [write_dng(work / f"d{i}.dng", expose(np.full((h, w, 3), 0.2), 0.01, s, rng), s, exposure_s=0.01, iso=100)
             for i in range(n)]

    def ours():
        for p in paths:
            decode_raw(p)

    def theirs():
        for p in paths:
            with rawpy.imread(str(p)) as r:
                r.postprocess(half_size=True, gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True)

    t_o, _ = timed(ours)
    t_b, _ = timed(theirs)
    return ("raw decode", f"{w}×{h}", n / t_o, "images/s", t_o / t_b, "vs rawpy postprocess(half_size)")


def _brackets(rates, times, gain, read_dn, white, rng):
    imgs, sats = [], []
    for t in times:
        d = rng.poisson(rates * t * gain) / gain + rng.normal(0, read_dn, rates.shape)
        sats.append(np.any(d >= white, axis=-1))
        imgs.append(np.minimum(d, white))
    return imgs, sats


def bench_merge(h: int, w: int, repeat: int):
    import cv2

    from btfkit.processing.hdr import merge_brackets

    rng = np.random.default_rng(1)
    times = [0.1, 0.1 / 16, 0.1 / 256]
    rates = np.full((h, w, 3), 1e4)
    imgs, sats = _brackets(rates, times, 1.5, 2.0, 15000.0, rng)
    t_o, _ = timed(lambda: merge_brackets(imgs, sats, times, gain_e_per_dn=1.5, read_noise_dn=2.0), repeat)
    ldr = [np.clip(im / 15000 * 255, 0, 255).astype(np.uint8) for im in imgs]
    resp = np.linspace(0, 1, 256, dtype=np.float32).reshape(256, 1, 1).repeat(3, axis=2) + 1e-4
    deb = cv2.createMergeDebevec()
    t_b, _ = timed(lambda: deb.process(ldr, np.array(times, np.float32), resp), repeat)
    return ("HDR merge (3 brackets)", f"{w}×{h}", 1 / t_o, "merges/s", t_o / t_b, "vs cv2.MergeDebevec")


def bench_rectify(h: int, w: int, texels: int, repeat: int):
    import cv2

    from btfkit.processing.rectify import cfa_channel_offsets, sample_channels_at

    rng = np.random.default_rng(2)
    img = rng.uniform(0, 1, (h // 2, w // 2, 3)).astype(np.float32)
    px = np.stack(np.meshgrid(np.linspace(10, w - 10, texels), np.linspace(10, h - 10, texels)), -1)
    off = cfa_channel_offsets(np.array([[0, 1], [1, 2]]))
    t_o, _ = timed(lambda: sample_channels_at(img, px, off), repeat)
    m = ((px - 0.5) / 2).astype(np.float32)
    t_b, _ = timed(lambda: cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR), repeat)
    return ("rectification", f"{w}×{h} → {texels}²", 1 / t_o, "images/s", t_o / t_b, "vs one cv2.remap")


def bench_build_memory(work: Path, V: int, L: int, R: int):
    from btfkit.store.cube import create_cube

    img = np.random.default_rng(3).normal(size=(R, R, 3)).astype(np.float32)
    mask = np.zeros((R, R), np.uint8)
    nbytes = V * L * R * R * 3 * 4
    block = max(1 << 20, nbytes // 16)
    tracemalloc.start()
    t0 = time.perf_counter()
    with create_cube(work / "m.zarr", (V, L, R, R, 3), tile=32, attrs={"working_space": "sRGB", "cos_included": True},
                     block_bytes=block) as w:
        for v in range(V):
            for l in range(L):
                w.write_image(v, l, img, mask)
        for v in range(V):
            w.write_view_dirs(v, np.array([0, 0, 1.0]))
        for l in range(L):
            w.write_light_dirs(l, np.array([0, 0, 1.0]))
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return ("cube build (stream)", f"{V}×{L}×{R}²", V * L / dt, "images/s", peak / nbytes,
            f"peak {peak / 2**20:.0f} MiB of a {nbytes / 2**20:.0f} MiB cube (ratio = peak/cube)")


def hdr_table(n: int):
    import cv2

    from btfkit.processing.hdr import merge_brackets

    rng = np.random.default_rng(4)
    gain, read_dn, white = 1.5, 2.0, 15000.0
    times = [0.1, 0.1 / 16, 0.1 / 256]
    rates = np.geomspace(1e3, 1e7, 9)
    R = np.repeat(rates[:, None], n, axis=1)[..., None].repeat(3, -1)
    imgs, sats = _brackets(R, times, gain, read_dn, white, rng)
    rows = []

    def stats(name, merged):
        m = merged[..., 1].astype(np.float64)
        ok = np.isfinite(m).all(axis=1)
        bias = np.where(ok, m.mean(axis=1) / rates - 1, np.nan)
        noise = np.where(ok, m.std(axis=1) / rates, np.nan)
        rows.append((name, bias, noise))

    for k in (1, 2, 3):
        r = merge_brackets(imgs[:k], sats[:k], times[:k], gain_e_per_dn=gain, read_noise_dn=read_dn, ratio_policy="exif")
        m = np.where((r.used == 0)[..., None], np.nan, r.rate)
        stats(f"btfkit, {k} bracket{'s' * (k > 1)}", m)
    ldr = [np.clip(np.rint(im / white * 255), 0, 255).astype(np.uint8) for im in imgs]
    resp = np.linspace(0, 1, 256, dtype=np.float32).reshape(256, 1, 1).repeat(3, axis=2) + 1e-4
    tt = np.array(times, np.float32)
    scale = white  # OpenCV's radiance is in response units per second
    stats("cv2.MergeDebevec", cv2.createMergeDebevec().process(ldr, tt, resp) * scale)
    stats("cv2.MergeRobertson", cv2.createMergeRobertson().process(ldr, tt, resp) * scale)
    return rates, rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, runs in seconds")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if a.smoke:
            rows = [bench_decode(work, 128, 96, 4), bench_merge(96, 128, 2), bench_rectify(96, 128, 32, 3),
                    bench_build_memory(work, 5, 5, 64)]
            n = 200
        else:
            rows = [bench_decode(work, 640, 480, 20), bench_merge(480, 640, 5), bench_rectify(480, 640, 256, 10),
                    bench_build_memory(work, 81, 81, 128)]
            n = 5000
        print(f"{'stage':<24} {'size':<18} {'rate':>10} {'unit':<10} {'ratio':>7}  baseline")
        print("-" * 100)
        for name, size, rate, unit, ratio, note in rows:
            print(f"{name:<24} {size:<18} {rate:>10.1f} {unit:<10} {ratio:>7.2f}  {note}")
        rates, hdr = hdr_table(n)
        print()
        print("HDR merge: relative bias / relative noise (std) of the merged rate, green, per true rate (DN/s)")
        print(f"{'method':<22} " + " ".join(f"{r:>13.0e}" for r in rates))
        print("-" * (23 + 14 * len(rates)))
        for name, bias, noise in hdr:
            cells = " ".join("            -" if not np.isfinite(b) else f"{100 * b:+5.1f}/{100 * s:5.1f}%" for b, s in zip(bias, noise))
            print(f"{name:<22} {cells}")


if __name__ == "__main__":
    main()
