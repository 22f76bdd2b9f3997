"""Processing speed, memory and HDR quality against baselines measured in the same run.

    python benchmarks/bench_processing.py [--smoke | --full] [--workers N]

Speed (images per second, ratio = btfkit time / baseline time):
- raw decode: ``decode_raw`` (half-size CFA binning) vs rawpy's own
  ``postprocess`` (half_size, linear, no auto-brightening);
- HDR merge of 3 brackets: ``merge_brackets`` vs OpenCV's ``MergeDebevec``;
- rectification: ``sample_channels_at`` (per-CFA-site bilinear) vs one plain
  ``cv2.remap`` of the RGB image at the same positions; the cube builder's
  rectification (each channel the mean of its photosites wholly inside the
  texel: ``pixel_texels`` + ``texel_site_means``) of the default dome's
  cameras vs ``sample_channels_at`` at the same texels;
- cube build memory: traced peak of streaming V×L images into a cube
  (``create_cube``) against the cube's size;
- cube build end to end (``build_cube``, process pool and staging file) of
  a synthetic dome: peak resident memory of the process tree, wall time and
  peak disk against the bound of :mod:`btfkit.processing.build`.  ``--full``
  builds the full-size cube, 81 × 81 directions × 256² texels RGB, from
  1280 × 960 DNGs (minutes); the other modes build a scaled one.

HDR quality on the same simulated brackets (shot + read noise, 4 stops
apart, a ramp of rates over 5 decades): relative bias and noise of the
merged rate, for btfkit with 1…3 brackets, and for OpenCV's MergeDebevec and
MergeRobertson given the same data quantised to 8 bits with a linear response
(OpenCV merges 8-bit images only).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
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


def bench_rectify_whole(repeat: int):
    from btfkit.config import default_rig
    from btfkit.processing.rectify import (cfa_channel_offsets, pixel_texels, project_texels, sample_channels_at,
                                           texel_site_means)
    from btfkit.rig.sim.dome import SimDome

    cal = SimDome(default_rig()).true_calibration()
    grid, pattern = cal.grid, np.array([[0, 1], [1, 2]])
    cams = [c.camera for c in cal.cameras]
    rng = np.random.default_rng(4)
    planes = [rng.uniform(0, 1, (c.height // 2, c.width // 2, 4)).astype(np.float32) for c in cams]

    def whole():
        for c, pl in zip(cams, planes):
            texel_site_means(pl, pattern, pixel_texels(c, grid), (grid.rows, grid.cols))

    def bilinear():
        for c, pl in zip(cams, planes):
            rgb = np.stack([pl[..., 0], pl[..., 1:3].mean(-1), pl[..., 3]], -1)
            sample_channels_at(rgb, project_texels(c, grid)[0], cfa_channel_offsets(pattern))

    t_o, _ = timed(whole, repeat)
    t_b, _ = timed(bilinear, repeat)
    c = cams[0]
    return ("rectification, whole", f"{c.width}×{c.height} → {grid.rows}²", len(cams) / t_o, "images/s", t_o / t_b,
            "vs sample_channels_at")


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


# -- end-to-end build: synthetic dome, process tree memory, disk -------------

def synthetic_dome(folder: Path, n_dirs: int, rows: int, width: int, height: int, *, bracket_every: int = 9, seed: int = 5):
    """A capture dataset of ``n_dirs`` cameras × ``n_dirs`` lights on the Bonn
    81 directions (cameras at 0.6 m, lights at 0.5 m, looking at a rows²
    texel sample of 0.5 mm pitch that fills ~70 % of the image height) and
    its calibration.  Rendering 81 × 81 frames would take hours, so every
    pair reuses a few DNGs: most pairs one 10 ms frame (two mosaics,
    alternating), every ``bracket_every``-th pair three brackets 2 stops
    apart of a scene with saturated highlights.  The manifest lists one
    frame per (camera, light, bracket), as a capture would."""
    from btfkit.geometry import PinholeCamera, SampleGrid, bonn81, look_at
    from btfkit.rig.sim.dng import dng_bytes
    from btfkit.rig.sim.sensor import SensorModel, expose
    from btfkit.store.calibration import Calibration, CameraCalibration, LightCalibration
    from btfkit.store.dataset import open_dataset, sha256_file

    dirs = bonn81().vectors[:n_dirs]
    grid = SampleGrid(rows, rows, 0.0005)
    sensor = SensorModel(width=width, height=height)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width] / max(width, height)
    texture = 0.05 + 0.3 * (0.5 + 0.5 * np.sin(40 * xx) * np.cos(30 * yy))
    scene = np.repeat(texture[..., None], 3, -1) * np.array([1.0, 0.8, 0.6])
    shiny = scene.copy()
    shiny[(xx - 0.4) ** 2 + (yy - 0.35) ** 2 < 0.01] = 6.0  # a highlight 2 stops over full scale at 10 ms
    raw = folder / "raw" / "shared"
    raw.mkdir(parents=True)
    shots = {}
    for name, img, times in (("a", scene, [0.01]), ("b", scene[::-1], [0.01]), ("h", shiny, [0.01, 0.0025, 0.000625])):
        shots[name] = []
        for k, t in enumerate(times):
            rel = f"raw/shared/{name}_b{k}.dng"
            (folder / rel).write_bytes(dng_bytes(expose(img, t, sensor, rng), sensor, exposure_s=t, iso=100))
            shots[name].append((rel, t, sha256_file(folder / rel), (folder / rel).stat().st_size))
    f = 0.7 * height * 0.6 / grid.height
    K = [[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1]]
    k_cam = np.asarray(sensor.sensitivity) / sensor.gain_e_per_dn  # DN/s per unit radiance
    cams = [CameraCalibration(f"C{i:02d}", f"S{i:02d}", PinholeCamera(K, np.zeros(5), *look_at(0.6 * d, (0, 0, 0), (0, 0, 1)),
                                                                       width, height, f"C{i:02d}"), k_cam)
            for i, d in enumerate(dirs)]
    lights = [LightCalibration(f"L{i:02d}", 0.5 * d, np.ones(3)) for i, d in enumerate(dirs)]
    frames = []
    for v, c in enumerate(cams):
        for l, li in enumerate(lights):
            name = "h" if (v * n_dirs + l) % bracket_every == 0 else "ab"[(v + l) % 2]
            for k, (rel, t, sha, size) in enumerate(shots[name]):
                frames.append({"file": rel, "sha256": sha, "size": size, "camera": c.id, "serial": c.serial,
                               "light": li.id, "exposure_s": t, "iso": 100, "bracket": k})
    manifest = {"format": "btfkit-dataset", "version": 1, "session_id": "synthetic-full", "sample_id": "synthetic",
                "rig": {}, "plan": {}, "frames": frames}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return open_dataset(folder), Calibration(cams, lights, grid, source="synthetic"), sensor


def _proc_tree(root: int) -> list[int]:
    """``root`` and its descendants (the pool's forkserver and workers)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    tree, frontier = [root], [root]
    while frontier:
        frontier = [p for p, pp in parent.items() if pp in frontier]
        tree += frontier
    return tree


def _status_kib(pid: int, keys=("VmRSS", "VmHWM")) -> dict:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                k = line.split(":", 1)[0]
                if k in keys:
                    out[k] = int(line.split()[1])
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    out["Pss"] = int(line.split()[1])
    except OSError:
        pass
    return out


def _disk_bytes(folder: Path) -> int:
    """Bytes allocated under ``folder`` (the staging files are sparse until written)."""
    total = 0
    for root, _dirs, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_blocks * 512
            except OSError:
                pass
    return total


class TreeSampler(threading.Thread):
    """Samples the resident memory of this process and its descendants and
    the disk used under a folder every ``period`` seconds.  Peaks shorter
    than a period can be missed by the summed RSS; each process's own
    high-water mark (VmHWM, exact) is kept as well, and their sum bounds
    the concurrent peak from above."""

    def __init__(self, folder: Path, period: float = 0.2):
        super().__init__(daemon=True)
        self.folder, self.period = folder, period
        self.peak_rss = self.peak_pss = self.peak_disk = 0
        self.hwm: dict[int, int] = {}
        self._halt = threading.Event()

    def sample(self):
        rss = pss = 0
        for pid in _proc_tree(os.getpid()):
            s = _status_kib(pid)
            rss += s.get("VmRSS", 0) * 1024
            pss += s.get("Pss", 0) * 1024
            self.hwm[pid] = max(self.hwm.get(pid, 0), s.get("VmHWM", 0) * 1024)
        self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
        self.peak_disk = max(self.peak_disk, _disk_bytes(self.folder))

    def run(self):
        while not self._halt.wait(self.period):
            self.sample()

    def stop(self):
        self._halt.set()
        self.join()
        self.sample()


def stated_bound(workers: int, width: int, height: int, brackets: int, image_bytes: int, memory_bytes: int) -> int:
    """The memory bound of :mod:`btfkit.processing.build`'s docstring for
    this build, without the interpreters and libraries themselves: the
    larger of the pairs phase and the rechunk phase."""
    pair = (4 * brackets + 8 * 4) * (height // 2) * (width // 2) * 3
    return max(workers * pair + 2 * workers * image_bytes, 3 * memory_bytes)


def bench_build_full(work: Path, n_dirs: int, rows: int, width: int, height: int, workers: int, *, verbose: bool = False):
    """build_cube of a synthetic dome (see :func:`synthetic_dome`) under a
    :class:`TreeSampler`; returns a dict of the measurements."""
    import resource

    from btfkit.processing.build import build_cube
    from btfkit.processing.options import ProcessingOptions

    t0 = time.perf_counter()
    ds, cal, sensor = synthetic_dome(work / "session", n_dirs, rows, width, height)
    t_setup = time.perf_counter() - t0
    opt = ProcessingOptions()
    out = work / "out"
    out.mkdir(parents=True)
    sampler = TreeSampler(out)
    sampler.sample()
    baseline = sampler.peak_rss
    pairs = n_dirs * n_dirs
    phase = {}

    def progress(done, total):
        if done == pairs:
            phase["pairs_s"] = time.perf_counter() - t1
        if verbose and (done % max(1, total // 20) == 0 or done == total):
            print(f"  {done}/{total} {time.perf_counter() - t1:7.1f} s  rss {sampler.peak_rss / 2**20:6.0f} MiB"
                  f"  disk {sampler.peak_disk / 2**30:5.2f} GiB", file=sys.stderr, flush=True)

    sampler.start()
    t1 = time.perf_counter()
    try:
        cube = build_cube(ds, cal, out / "cube.zarr", config=opt, gain_e_per_dn=sensor.gain_e_per_dn,
                          read_noise_dn=sensor.read_noise_e / sensor.gain_e_per_dn, workers=workers,
                          progress=progress, on_warning=lambda m: None)
    finally:
        wall = time.perf_counter() - t1
        sampler.stop()
    assert cube.shape == (n_dirs, n_dirs, rows, rows, 3)
    nbytes = pairs * rows * rows * 3 * 4
    return {
        "cube": f"{n_dirs}×{n_dirs}×{rows}²×3", "images": f"{width}×{height}", "workers": workers,
        "cube_bytes": nbytes, "mask_bytes": pairs * rows * rows,
        "setup_s": t_setup, "wall_s": wall, "pairs_s": phase.get("pairs_s", wall),
        "peak_rss": sampler.peak_rss, "peak_pss": sampler.peak_pss, "rss_before": baseline,
        "sum_hwm": sum(sampler.hwm.values()), "processes": len(sampler.hwm),
        "main_maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "peak_disk": sampler.peak_disk, "cube_disk": _disk_bytes(out),
        "bound": stated_bound(workers, width, height, 3, rows * rows * 3 * 4, opt.memory_bytes),
    }


def _size(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if abs(n) >= 2**30 else f"{n / 2**20:.0f} MiB"


def print_build(r: dict):
    print(f"cube build, end to end: {r['cube']} from {r['images']} DNGs, {r['workers']} workers")
    print(f"  cube {_size(r['cube_bytes'])} float32 + {_size(r['mask_bytes'])} mask;"
          f" wall {r['wall_s']:.0f} s ({r['pairs_s']:.0f} s pairs, {r['wall_s'] - r['pairs_s']:.0f} s rechunk);"
          f" setup {r['setup_s']:.0f} s")
    print(f"  peak RSS, process tree (sampled, {r['processes']} processes): {_size(r['peak_rss'])}"
          f" (PSS {_size(r['peak_pss'])}; {_size(r['rss_before'])} before the build);"
          f" sum of per-process high-water marks {_size(r['sum_hwm'])}; main process {_size(r['main_maxrss'])}")
    print(f"  stated bound (build.py, without interpreters): {_size(r['bound'])};"
          f" peak RSS − RSS before = {_size(r['peak_rss'] - r['rss_before'])}")
    print(f"  disk: peak {_size(r['peak_disk'])} beside the output (staging + cube), cube {_size(r['cube_disk'])}")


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
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--smoke", action="store_true", help="tiny sizes, runs in seconds")
    size.add_argument("--full", action="store_true",
                      help="only the end-to-end build of a full-size cube (81×81×256²; minutes, ~8 GiB of disk)")
    ap.add_argument("--workers", type=int, default=None, help="build workers (default: the CPU count)")
    ap.add_argument("--tmp", default=None, help="folder for the temporary dataset and cube (default: the system's)")
    a = ap.parse_args(argv)
    workers = a.workers or os.cpu_count() or 1
    with tempfile.TemporaryDirectory(dir=a.tmp) as tmp:
        work = Path(tmp)
        if a.full:
            print_build(bench_build_full(work, 81, 256, 1280, 960, workers, verbose=True))
            return
        if a.smoke:
            rows = [bench_decode(work, 128, 96, 4), bench_merge(96, 128, 2), bench_rectify(96, 128, 32, 3),
                    bench_rectify_whole(1), bench_build_memory(work, 5, 5, 64)]
            n = 200
        else:
            rows = [bench_decode(work, 640, 480, 20), bench_merge(480, 640, 5), bench_rectify(480, 640, 256, 10),
                    bench_rectify_whole(5), bench_build_memory(work, 81, 81, 128)]
            n = 5000
        build = bench_build_full(work / "e2e", *((3, 32, 128, 96) if a.smoke else (9, 256, 1280, 960)), workers)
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
        print()
        print_build(build)


if __name__ == "__main__":
    main()
