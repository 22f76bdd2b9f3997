"""Radiometric calibration accuracy against the number of frames, so that a
technician can pick how many to take.

* **Sensor noise** (``btfkit calibrate noise``): the default rig's sensor
  (3 e⁻/DN, 3 e⁻ read noise, 5 e⁻/s dark current) on one camera
  (640×480), N flat and N dark pairs at N exposure times from 0.5/N to
  0.5 s; per N, over the seeds: the worst channel's gain, read noise and
  dark current error against the truth, and the reported 1σ of the gain
  beside its error (|error|/σ ≈ 1 when the uncertainty is right).
* **Lights** (``btfkit calibrate radiometry``): the default dome with
  unequal lights (10 % brightness and 5 % colour spread), the white
  reference seen by the first k cameras; per k: the worst light's
  intensity error (%) and CIEDE2000 against the truth.

Frames go through DNG files and the cube builder's decoding, as in the
commands.  Medians over the seeds.

    python benchmarks/bench_radiometry.py [--smoke] [--seeds S] [--pairs 3,5,10,20] [--cameras 1,2,5]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from btfkit.calibration.noise import photon_transfer
from btfkit.calibration.radiometry import WHITE_REFERENCE_ALBEDO, light_colour_difference, light_radiometry
from btfkit.cli.radiometric import noise_pairs, sim_calibration, white_frames_from_folder, write_white_frames
from btfkit.config import default_rig
from btfkit.rig.sim.dome import SimDome
from btfkit.rig.sim.radiometric_scenes import photon_transfer_frames, white_reference_frames


def _noise_errors(dome, cid, n, seed, folder: Path):
    frames = photon_transfer_frames(dome, cid, np.linspace(0.5 / n, 0.5, n), seed=seed)
    stats = {}
    for kind, pairs in frames.items():
        paths = []
        for i, (a, b, _) in enumerate(pairs):
            for k, data in enumerate((a, b)):
                p = folder / f"{kind}{i}{'ab'[k]}.dng"
                p.write_bytes(data)
                paths.append(p)
        stats[kind] = noise_pairs(paths, kind)
    res = photon_transfer(stats["flat"][0], stats["dark"][0], stats["flat"][1])
    s = dome.sensor(cid)
    k_true = 1 / s.gain_e_per_dn
    ch = list(res.channels.values())
    gain = max(abs(c.gain_dn_per_e / k_true - 1) for c in ch)
    ratio = max(abs(c.gain_dn_per_e - k_true) / c.gain_sigma for c in ch)
    read = max(abs(c.read_noise_e / s.read_noise_e - 1) for c in ch)
    dark = max(abs(c.dark_current_e_per_s - s.dark_current_e_per_s) for c in ch)
    return 100 * gain, 100 * read, dark, ratio


def noise_table(pairs, seeds):
    dome = SimDome(default_rig())
    print("sensor noise: worst channel over 3, median over seeds")
    print(f"{'pairs':>5} {'gain err %':>10} {'|err|/1σ':>9} {'read err %':>10} {'dark err e-/s':>13}")
    print("-" * 51)
    for n in pairs:
        rows = []
        for seed in range(seeds):
            with tempfile.TemporaryDirectory() as d:
                rows.append(_noise_errors(dome, "cam0", n, seed, Path(d)))
        g, r, dk, q = np.median(np.array(rows), axis=0)
        print(f"{n:>5} {g:>10.3f} {q:>9.2f} {r:>10.3f} {dk:>13.3f}")


def lights_table(cameras, seeds, lights):
    rig = default_rig()
    rig = rig.model_copy(update={"sim": rig.sim.model_copy(update={"light_intensity_spread": 0.1,
                                                                      "light_colour_spread": 0.05})})
    dome = SimDome(rig)
    cal = sim_calibration(dome, rig)
    ids = list(dome.lights)[:lights]
    print()
    print(f"lights: worst of {len(ids)} lights, median over seeds")
    print(f"{'cameras':>7} {'intensity err %':>15} {'ΔE00':>7}")
    print("-" * 31)
    for k in cameras:
        cams = list(dome.cameras)[:k]
        rows = []
        for seed in range(seeds):
            with tempfile.TemporaryDirectory() as d:
                write_white_frames(white_reference_frames(dome, ids, cams, seed=seed), Path(d))
                res = light_radiometry(white_frames_from_folder(d, cams), cal, WHITE_REFERENCE_ALBEDO)
            true = dome.light_intensity
            rows.append((max(100 * np.abs(r.intensity / true[l] - 1).max() for l, r in res.items()),
                         max(light_colour_difference(r.intensity, true[l]) for l, r in res.items())))
        e, de = np.median(np.array(rows), axis=0)
        print(f"{k:>7} {e:>15.4f} {de:>7.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="a tiny run (CI)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--pairs", default="3,5,10,20")
    ap.add_argument("--cameras", default="1,2,5")
    ap.add_argument("--lights", type=int, default=20)
    a = ap.parse_args(argv)
    if a.smoke:
        a.seeds, a.pairs, a.cameras, a.lights = 1, "3", "1", 2
    noise_table([int(x) for x in a.pairs.split(",")], a.seeds)
    lights_table([int(x) for x in a.cameras.split(",")], a.seeds, a.lights)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
