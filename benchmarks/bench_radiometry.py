"""Radiometric calibration accuracy against the number of frames, so that a
technician can pick how many to take.

* **Sensor noise** (``btfkit calibrate noise``): the default rig's sensor
  (3 e⁻/DN, 3 e⁻ read noise, 5 e⁻/s dark current) on one camera
  (640×480), N flat and N dark pairs at N exposure times from 0.5/N to
  0.5 s; per N, over the seeds: the worst channel's gain, read noise and
  dark current error against the truth, and the reported 1σ of the gain
  beside its error (|error|/σ ≈ 1 when the uncertainty is right).
* **Lights** (``btfkit calibrate radiometry``): the default dome, whose
  lights are unequal (10 % brightness and 5 % colour spread), the white
  reference seen by the first k cameras; per k: the worst light's
  intensity error (%) and CIEDE2000 against the truth.
* **Colour** (``btfkit calibrate colour``): the simulated chart under the
  light nearest the zenith, seen by one camera (the D5100's sensitivities);
  the white balance and transform fitted on N of the 24 patches (random
  subsets with at least two neutrals; 24: leave-one-out), scored on the
  patches left out; per N and method: the median over the draws of the
  held-out median and max CIEDE2000.
* **Cube** (:func:`btfkit.pipeline.compare_calibrations`): one session of
  the default dome processed with the nominal calibration (the rig's light
  intensities, the raw files' matrices) and with the calibrated one (the
  lights from the white reference, the chart's transform), each cube
  against the simulator's truth: relative RMSE of the BTF values and the
  median / 95th percentile CIEDE2000 of their reflectance factors; for the
  ideal camera and for the D5100 behind the dome (``[sim] spectral_camera``).

Frames go through DNG files and the cube builder's decoding, as in the
commands.  Medians over the seeds.

    python benchmarks/bench_radiometry.py [--smoke] [--seeds S] [--pairs 3,5,10,20] [--cameras 1,2,5]
        [--patches 24,18,12,8] [--draws D] [--cube-cameras N] [--cube-lights M]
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
    rig = default_rig()  # its lights: 10 % brightness and 5 % colour spread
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


def _chart_rgb(dome, folder: Path) -> np.ndarray:
    """Camera RGB (24, 3) of the simulated chart under the zenith light, seen by the first camera."""
    from btfkit.calibration.colour import locate_chart, normalise_samples, sample_patches
    from btfkit.geometry.colour_chart import ColourChartLayout
    from btfkit.processing.raw import decode_raw
    from btfkit.rig.sim.spectral import chart_shots

    cid = next(iter(dome.cameras))
    light = max(dome.lights, key=lambda l: dome.lights[l].position[2] / np.linalg.norm(dome.lights[l].position))
    path = folder / "chart.dng"
    path.write_bytes(chart_shots(dome, light, [cid])[cid].dng)
    raw, layout = decode_raw(path), ColourChartLayout()
    s = sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s, locate_chart(raw.rgb, layout)[0], layout)
    cal = dome.true_calibration()
    return normalise_samples(s, cal.camera(cid).camera, cal.camera(cid).radiometric)


def _subsets(n: int, draws: int, rng) -> list[np.ndarray]:
    """``draws`` keep masks of ``n`` patches with at least two neutrals (n = 24: leave-one-out)."""
    from btfkit.geometry.colour_chart import NEUTRAL_PATCHES

    if n >= 24:
        return [np.arange(24) != k for k in range(24)]
    out = []
    while len(out) < draws:
        keep = np.zeros(24, bool)
        keep[rng.choice(24, n, replace=False)] = True
        if keep[list(NEUTRAL_PATCHES)].sum() >= 2:
            out.append(keep)
    return out


def colour_table(patches, draws):
    from btfkit.calibration.colour import METHODS, held_out_errors

    with tempfile.TemporaryDirectory() as d:
        cam = _chart_rgb(SimDome(default_rig()), Path(d))
    methods = [m for m in METHODS if m.scale_invariant][:2]  # the 3×3 and the root-polynomial of degree 2
    print()
    print(f"colour: held-out CIEDE2000 against the patches used (one camera, median over {draws} draws)")
    print(f"{'patches':>7} " + " ".join(f"{m.label.split(' (')[0] + ' median':>26} {'max':>6}" for m in methods))
    print("-" * (8 + 34 * len(methods)))
    rng = np.random.default_rng(0)
    for n in patches:
        keeps = _subsets(n, draws, rng)
        cells = []
        for m in methods:
            errs = [held_out_errors(cam, k, m) for k in keeps]
            if n >= 24:  # leave-one-out: one held-out patch per fit
                e = np.concatenate(errs)
                cells.append((np.median(e), e.max()))
            else:
                cells.append((np.median([np.median(e) for e in errs]), np.median([e.max() for e in errs])))
        print(f"{n:>7} " + " ".join(f"{med:>26.2f} {mx:>6.2f}" for med, mx in cells))


def cube_table(n_cameras: int, n_lights: int, supersample: int | None = None):
    from btfkit.pipeline import compare_calibrations

    print()
    print(f"cube against the truth: nominal vs calibrated, {n_cameras} cameras × {n_lights} lights")
    print(f"{'camera':>18} {'calibration':>11} {'rel RMSE':>9} {'ΔE00 median':>11} {'p95':>6}")
    print("-" * 59)
    for spectral in (None, "Nikon 5100 (NPL)"):
        rig = default_rig()
        sim = {"spectral_camera": spectral, **({"supersample": supersample} if supersample else {})}
        rig = rig.model_copy(update={"sim": rig.sim.model_copy(update=sim)})
        with tempfile.TemporaryDirectory() as d:
            r = compare_calibrations(rig, d, cameras=[c.id for c in rig.cameras][:n_cameras],
                                     lights=[l.id for l in rig.lights][:n_lights])
        for name in ("nominal", "calibrated"):
            e = r[name]
            print(f"{spectral or 'ideal Rec.709':>18} {name:>11} {e['rel_rmse']:>9.4f} {e['delta_e_median']:>11.2f} "
                  f"{e['delta_e_p95']:>6.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="a tiny run (CI)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--pairs", default="3,5,10,20")
    ap.add_argument("--cameras", default="1,2,5")
    ap.add_argument("--lights", type=int, default=20)
    ap.add_argument("--patches", default="24,18,12,8")
    ap.add_argument("--draws", type=int, default=50)
    ap.add_argument("--cube-cameras", type=int, default=5)
    ap.add_argument("--cube-lights", type=int, default=20)
    a = ap.parse_args(argv)
    if a.smoke:
        a.seeds, a.pairs, a.cameras, a.lights, a.patches, a.draws = 1, "3", "1", 2, "24,8", 3
        a.cube_cameras, a.cube_lights = 1, 2
    noise_table([int(x) for x in a.pairs.split(",")], a.seeds)
    lights_table([int(x) for x in a.cameras.split(",")], a.seeds, a.lights)
    colour_table([int(x) for x in a.patches.split(",")], a.draws)
    cube_table(a.cube_cameras, a.cube_lights, supersample=1 if a.smoke else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
