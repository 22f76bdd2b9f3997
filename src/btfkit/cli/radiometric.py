"""``btfkit calibrate noise`` and ``btfkit calibrate radiometry``, and the
radiometric part of ``btfkit calibrate check``.

Images are read as the cube builder reads them (:func:`btfkit.processing.raw.decode_raw`);
with ``--sim`` the simulated dome writes its DNG frames into a folder first
(``--frames DIR`` keeps them) and they are read back the same way.
"""

from __future__ import annotations

import sys

import tempfile
from pathlib import Path

import numpy as np

from .output import add_json, emit
from .overwrite import add_force, write_calibration_output

__all__ = ["register", "white_frames_from_folder", "write_white_frames", "noise_pairs", "radiometric_check",
           "sim_calibration"]

_RAW_EXT = (".dng", ".nef", ".cr2", ".cr3", ".arw", ".raf", ".orf", ".rw2", ".pef", ".tif", ".tiff")


def register(cs) -> None:
    """Add ``noise`` and ``radiometry`` to the ``calibrate`` subparsers ``cs``."""
    n = cs.add_parser("noise", help="sensor gain, read noise and dark current from flat and dark pairs (EMVA 1288)")
    n.add_argument("images", nargs="*", help="flat frames, two per exposure time, in pairs (A1 B1 A2 B2 …)")
    n.add_argument("--dark", nargs="*", default=[], help="dark frames (lens capped), in pairs, two exposure times at least")
    n.add_argument("--camera", default=None, help="the camera the images are from (a camera of the calibration)")
    n.add_argument("--calibration", default=None, help="calibration JSON the noise is added to (with --sim: default "
                                                       "the simulator's geometry)")
    n.add_argument("--out", required=True, help="calibration JSON written with the noise section")
    n.add_argument("--sim", action="store_true", help="expose flat and dark pairs on the simulated dome instead")
    n.add_argument("--exposures", type=int, default=10, help="with --sim: exposure times (pairs of each kind)")
    n.add_argument("--frames", default=None, help="with --sim: keep the DNG frames in this folder")
    n.add_argument("--seed", type=int, default=0, help="with --sim: seed of the frames' noise")
    n.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    n.add_argument("--figure", default=None, help="PNG of the photon transfer curves and dark signals")
    add_force(n, "a calibration at --out other than --calibration (--out = --calibration keeps a dated backup)")
    add_json(n, "each camera's gain, read noise, dark current and linearity with their 1σ")
    n.set_defaults(run=_cmd_noise)

    r = cs.add_parser("radiometry", help="each light's intensity and colour from a white reference on the holder")
    r.add_argument("folder", nargs="?", help="FOLDER/<light>/<camera>.<ext> and FOLDER/off/<camera>.<ext> "
                                            "(every light off)")
    r.add_argument("--calibration", default=None, help="calibration JSON (cameras, light positions; with --sim: "
                                                       "default the simulator's geometry and the rig's nominal lights)")
    r.add_argument("--out", required=True, help="calibration JSON written with the measured intensities")
    r.add_argument("--albedo", type=_albedo, default=None,
                   help="white reference reflectance, one value or R,G,B (default 0.99: sintered PTFE)")
    r.add_argument("--border", type=int, default=3, help="texels of the target's edge left out (default 3)")
    r.add_argument("--sim", action="store_true", help="render the white reference on the simulated dome instead")
    r.add_argument("--frames", default=None, help="with --sim: keep the DNG frames in this folder")
    r.add_argument("--seed", type=int, default=0, help="with --sim: seed of the frames' noise")
    r.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    r.add_argument("--figure", default=None, help="PNG of the lights' relative intensities and chromaticities")
    add_force(r, "a calibration at --out other than --calibration (--out = --calibration keeps a dated backup)")
    add_json(r, "each light's intensity, relative intensity and colour with their 1σ")
    r.set_defaults(run=_cmd_radiometry)


def _albedo(text: str):
    import argparse

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) == 1:
        v = v * 3
    if len(v) != 3 or not all(0 < x <= 1 for x in v):
        raise argparse.ArgumentTypeError(f"expected one reflectance or R,G,B in (0, 1], got {text!r}")
    return tuple(v)


def _log(msg: str) -> None:
    from ..progress import log

    log(msg)


def _frames_dir(a, stack):
    if getattr(a, "frames", None):
        Path(a.frames).mkdir(parents=True, exist_ok=True)
        return Path(a.frames)
    return Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="btfkit-frames-")))


def sim_calibration(dome, rig):
    """The simulator's geometry with the rig's nominal light intensities (what ``calibrate dome`` gives)."""
    cal = dome.true_calibration()
    for lc in cal.lights:
        lc.intensity = np.asarray(rig.light(lc.id).intensity, float)
    cal.source = "simulator geometry, nominal lights"
    return cal


def _load_calibration(a, dome, rig):
    from ..errors import ConfigError
    from ..store.calibration import read_calibration

    if a.calibration:
        return read_calibration(a.calibration)
    if dome is None:
        raise ConfigError(f"calibrate {a.calibrate_command}: give --calibration FILE (the calibration the result is added to)")
    return sim_calibration(dome, rig)


def _pick_rig(a):
    from ..pipeline import load_rig

    return load_rig(a.rig)


# -- noise -------------------------------------------------------------------


def noise_pairs(paths, kind: str):
    """Pair statistics of ``paths`` taken two by two; each pair shares one exposure time."""
    from ..calibration.noise import pair_statistics
    from ..errors import DataError
    from ..processing.raw import decode_raw

    paths = [str(p) for p in paths]
    if len(paths) % 2:
        raise DataError(f"{paths[-1]}: the last {kind} frame has no partner ({kind} frames come in pairs)")
    stats, white = [], None
    for pa, pb in zip(paths[0::2], paths[1::2]):
        ra, rb = decode_raw(pa), decode_raw(pb)
        for r, p in ((ra, pa), (rb, pb)):
            if r.exposure_s is None:
                raise DataError(f"{p}: the file states no exposure time")
        if not np.isclose(ra.exposure_s, rb.exposure_s, rtol=1e-6, atol=0):
            raise DataError(f"{pa}, {pb}: the frames of a {kind} pair must share one exposure time "
                            f"({ra.exposure_s:g} s and {rb.exposure_s:g} s)")
        if ra.rgb.shape != rb.rgb.shape:
            raise DataError(f"{pa}, {pb}: frames of one pair differ in size")
        stats.append(pair_statistics(ra.rgb, rb.rgb, ra.exposure_s, saturated=ra.saturated | rb.saturated,
                                     names=(pa, pb)))
        white = ra.white_dn
    return stats, white


def _sim_noise_files(dome, cid, n, seed, folder: Path):
    from ..rig.sim.radiometric_scenes import photon_transfer_frames

    longest = 0.5
    exposures = np.linspace(longest / n, longest, n)
    frames = photon_transfer_frames(dome, cid, exposures, seed=seed)
    out = {}
    for kind, pairs in frames.items():
        out[kind] = []
        for i, (fa, fb, _) in enumerate(pairs):
            for k, data in enumerate((fa, fb)):
                p = folder / cid / f"{kind}_{i:02d}_{'ab'[k]}.dng"
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(data)
                out[kind].append(p)
    return out


def _noise_truth(dome, cid) -> dict:
    s = dome.sensor(cid)
    return {"gain_dn_per_e": 1.0 / s.gain_e_per_dn, "read_noise_e": s.read_noise_e,
            "dark_current_e_per_s": s.dark_current_e_per_s}


def _noise_row(res, truth=None) -> dict:
    row = {"n_flat_pairs": res.n_flat_pairs, "n_dark_pairs": res.n_dark_pairs, "channels": {}}
    for c, ch in res.channels.items():
        d = {"gain_dn_per_e": ch.gain_dn_per_e, "gain_sigma": ch.gain_sigma, "gain_e_per_dn": ch.gain_e_per_dn,
             "read_noise_e": ch.read_noise_e, "read_noise_sigma_e": ch.read_noise_sigma_e,
             "read_noise_dn": ch.read_noise_dn, "dark_current_e_per_s": ch.dark_current_e_per_s,
             "dark_current_sigma_e_per_s": ch.dark_current_sigma_e_per_s,
             "linearity_error_percent": ch.linearity_error_percent, "n_pairs_fit": ch.n_pairs_fit}
        if truth:
            d["truth"] = truth
            d["gain_error_percent"] = 100 * (ch.gain_dn_per_e / truth["gain_dn_per_e"] - 1)
            d["read_noise_error_percent"] = 100 * (ch.read_noise_e / truth["read_noise_e"] - 1)
            d["dark_current_error_e_per_s"] = ch.dark_current_e_per_s - truth["dark_current_e_per_s"]
        row["channels"][c] = d
    return row


def _noise_lines(cid, row) -> list[str]:
    lines = [f"{cid}: {row['n_flat_pairs']} flat pairs, {row['n_dark_pairs']} dark pairs"]
    for c, d in row["channels"].items():
        line = (f"  {c}: gain {d['gain_dn_per_e']:.4f} ± {d['gain_sigma']:.4f} DN/e- ({d['gain_e_per_dn']:.3f} e-/DN), "
                f"read noise {d['read_noise_e']:.3f} ± {d['read_noise_sigma_e']:.3f} e-, dark current "
                f"{d['dark_current_e_per_s']:.2f} ± {d['dark_current_sigma_e_per_s']:.2f} e-/s, linearity error "
                f"{d['linearity_error_percent']:.3f} %")
        if "truth" in d:
            line += (f"  [vs truth: gain {d['gain_error_percent']:+.2f} %, read noise "
                     f"{d['read_noise_error_percent']:+.2f} %]")
        lines.append(line)
    return lines


def _cmd_noise(a) -> int:
    from contextlib import ExitStack

    from ..calibration.noise import calibration_with_noise, photon_transfer
    from ..errors import ConfigError
    from ..store.calibration import write_calibration

    rig = _pick_rig(a)
    dome = None
    with ExitStack() as stack:
        if a.sim:
            if a.images or a.dark:
                raise ConfigError("calibrate noise: give images or --sim, not both")
            if a.exposures < 3:  # the longest reaches 90 % of the range, above the 70 % the gain is fitted to
                raise ConfigError(f"--exposures {a.exposures}: three at least (two below 70 % of saturation)")
            from ..rig.sim.dome import SimDome

            dome = SimDome(rig)
            cal = _load_calibration(a, dome, rig)
            folder = _frames_dir(a, stack)
            ids = [a.camera] if a.camera else [c.id for c in cal.cameras]
            inputs = {}
            for i, cid in enumerate(ids):
                if cid not in dome.cameras:
                    raise ConfigError(f"--camera {cid!r}: the rig has cameras {', '.join(dome.cameras)}")
                _log(f"camera {cid} ({i + 1}/{len(ids)}): exposing {a.exposures} flat and {a.exposures} dark pairs ...")
                inputs[cid] = _sim_noise_files(dome, cid, a.exposures, a.seed, folder)
        else:
            if not a.images:
                raise ConfigError("calibrate noise: give flat frames (and --dark frames) or --sim")
            cal = _load_calibration(a, None, rig)
            cid = a.camera or (cal.cameras[0].id if len(cal.cameras) == 1 else None)
            if cid is None:
                raise ConfigError("calibrate noise: name the camera the images are from (--camera ID)")
            cal.camera(cid)
            inputs = {cid: {"flat": a.images, "dark": a.dark}}
        results, rows, lines = {}, {}, []
        for cid, files in inputs.items():
            flats, white = noise_pairs(files["flat"], "flat")
            darks, _ = noise_pairs(files["dark"], "dark")
            results[cid] = photon_transfer(flats, darks, white)
            rows[cid] = _noise_row(results[cid], _noise_truth(dome, cid) if dome else None)
            lines += _noise_lines(cid, rows[cid])
    new = calibration_with_noise(cal, results, source="btfkit calibrate noise" + (" --sim" if a.sim else ""))
    for note in write_calibration_output(a.out, lambda tmp: write_calibration(tmp, new), a.force,
                                         updated=a.calibration):
        print(f"btfkit: note: {note}", file=sys.stderr)
    if a.figure:
        from ..calibration.noise import photon_transfer_figure

        photon_transfer_figure(results, a.figure)
        lines.append(f"wrote {a.figure}")
    lines.append(f"wrote {a.out} (noise of {len(results)} camera(s); processing weights its HDR merge with it)")
    emit(a, {"out": a.out, "cameras": rows}, "\n".join(lines))
    return 0


# -- lights ------------------------------------------------------------------


def _find(folder: Path, stem: str) -> Path | None:
    for ext in _RAW_EXT:
        for p in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if p.is_file():
                return p
    return None


def _robust_sigma(x) -> np.ndarray:
    """1σ per channel of an image's pixel noise from neighbour differences (MAD, robust to the scene)."""
    d = (x[:, 1:] - x[:, :-1]).reshape(-1, 3)
    return 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0) / np.sqrt(2)


def white_frames_from_folder(folder, camera_ids, light_ids=None):
    """{light: {camera: WhiteFrame}} of FOLDER/<light>/<camera>.<ext> against FOLDER/off/<camera>.<ext>."""
    from ..calibration.radiometry import WhiteFrame, check_off_frame
    from ..errors import DataError
    from ..processing.raw import decode_raw

    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: no such folder")
    lights = light_ids or sorted(p.name for p in folder.iterdir() if p.is_dir() and p.name != "off")
    if not lights:
        raise DataError(f"{folder}: no light folders (expected FOLDER/<light>/<camera>.<ext>)")
    off = {}
    for cid in camera_ids:
        p = _find(folder / "off", cid)
        if p is not None:
            off[cid] = decode_raw(p)
            noise = float(np.mean(_robust_sigma(off[cid].rgb)))
            check_off_frame(float(np.median(off[cid].rgb)), noise, cid)
    if not off:
        raise DataError(f"{folder}/off: no frame with every light off (expected off/<camera>.<ext>)")
    out = {}
    for lid in lights:
        out[lid] = {}
        for cid, dark in off.items():
            p = _find(folder / lid, cid)
            if p is None:
                continue
            r = decode_raw(p)
            t = r.exposure_s
            if t is None or dark.exposure_s is None or not np.isclose(t, dark.exposure_s, rtol=1e-6):
                raise DataError(f"{p}: exposure {t} s, the all-off frame of {cid} has {dark.exposure_s} s: they must match")
            if r.rgb.shape != dark.rgb.shape:
                raise DataError(f"{p}: size differs from the all-off frame of {cid}")
            out[lid][cid] = WhiteFrame((r.rgb - dark.rgb) / t, r.saturated | dark.saturated,
                                       np.sqrt(2) * _robust_sigma(dark.rgb) / t, str(p))
        if not out[lid]:
            raise DataError(f"{folder / lid}: no frame of any camera with an all-off frame")
    return out


def write_white_frames(frames: dict, folder: Path) -> None:
    for cid, data in frames["off"].items():
        (folder / "off").mkdir(parents=True, exist_ok=True)
        (folder / "off" / f"{cid}.dng").write_bytes(data)
    for lid, per in frames["lights"].items():
        (folder / lid).mkdir(parents=True, exist_ok=True)
        for cid, data in per.items():
            (folder / lid / f"{cid}.dng").write_bytes(data)


def _sim_white_folder(dome, folder: Path, seed: int, drift=None) -> Path:
    from ..progress import progress
    from ..rig.sim.radiometric_scenes import white_reference_frames

    _log(f"rendering the white reference under {len(dome.lights)} lights on {len(dome.cameras)} cameras ...")
    with progress("white reference (frames)", len(dome.cameras) * (len(dome.lights) + 1)) as up:
        frames = white_reference_frames(dome, seed=seed, drift=drift, progress=lambda d, t: up(d))
    write_white_frames(frames, folder)
    return folder


def _light_row(r, truth=None, colourspace="sRGB") -> dict:
    from ..calibration.radiometry import light_colour_difference

    row = {"intensity": r.intensity, "sigma": r.sigma, "relative": r.relative, "relative_sigma": r.relative_sigma,
           "rgb": r.rgb, "rgb_sigma": r.rgb_sigma, "xy": r.xy, "n_cameras": r.n_cameras, "n_texels": r.n_texels}
    if truth is not None:
        row["truth"] = truth
        row["intensity_error_percent"] = float(np.max(np.abs(100 * (r.intensity / truth - 1))))
        row["delta_e_2000"] = light_colour_difference(r.intensity, truth, colourspace)
    return row


def _cmd_radiometry(a) -> int:
    from contextlib import ExitStack

    from ..calibration.radiometry import WHITE_REFERENCE_ALBEDO, calibration_with_radiometry, light_radiometry
    from ..errors import ConfigError
    from ..store.calibration import write_calibration

    rig = _pick_rig(a)
    albedo = a.albedo or WHITE_REFERENCE_ALBEDO
    dome = None
    with ExitStack() as stack:
        if a.sim:
            if a.folder:
                raise ConfigError("calibrate radiometry: give a folder or --sim, not both")
            from ..rig.sim.dome import SimDome

            dome = SimDome(rig)
            cal = _load_calibration(a, dome, rig)
            folder = _sim_white_folder(dome, _frames_dir(a, stack), a.seed)
        else:
            if not a.folder:
                raise ConfigError("calibrate radiometry: give the image folder or --sim")
            cal = _load_calibration(a, None, rig)
            folder = Path(a.folder)
        frames = white_frames_from_folder(folder, [c.id for c in cal.cameras])
    n_frames = sum(len(v) for v in frames.values())
    _log(f"light intensities from {n_frames} frames of the white reference ({len(frames)} lights) ...")
    res = light_radiometry(frames, cal, albedo, border=a.border)
    new = calibration_with_radiometry(cal, res, albedo, source="btfkit calibrate radiometry" + (" --sim" if a.sim else ""))
    for note in write_calibration_output(a.out, lambda tmp: write_calibration(tmp, new), a.force,
                                         updated=a.calibration):
        print(f"btfkit: note: {note}", file=sys.stderr)
    rows, lines = {}, []
    if a.figure:
        from ..calibration.radiometry import light_radiometry_figure

        light_radiometry_figure(res, a.figure, truth={l: dome.seen_light_intensity(l) for l in res} if dome else None)
    for lid, r in res.items():
        rows[lid] = _light_row(r, dome.seen_light_intensity(lid) if dome else None)
        line = (f"{lid}: relative {r.relative:.4f} ± {r.relative_sigma:.4f}, rgb {r.rgb[0]:.4f} {r.rgb[1]:.4f} "
                f"{r.rgb[2]:.4f}, xy {r.xy[0]:.4f} {r.xy[1]:.4f}, {r.n_cameras} cameras, {r.n_texels} texels")
        if dome is not None:
            line += f"  [vs truth: {rows[lid]['intensity_error_percent']:.3f} %, ΔE00 {rows[lid]['delta_e_2000']:.3f}]"
        lines.append(line)
    summary = {"lights": len(res), "frames": n_frames + len({c for v in frames.values() for c in v})}
    if dome is not None and not (rig.sim and (rig.sim.light_intensity_spread or rig.sim.light_colour_spread)):
        lines.append("note: the simulated lights emit their nominal intensities (the rig's [sim] "
                     "light_intensity_spread and light_colour_spread are 0)")
    if dome is not None:
        summary["max_intensity_error_percent"] = max(r["intensity_error_percent"] for r in rows.values())
        summary["max_delta_e_2000"] = max(r["delta_e_2000"] for r in rows.values())
        lines.append(f"worst vs truth: intensity {summary['max_intensity_error_percent']:.3f} %, "
                     f"ΔE00 {summary['max_delta_e_2000']:.3f}")
    lines.append(f"wrote {a.out} (lights[].intensity: the measured intensities, which processing divides by)"
                 + (f" and {a.figure}" if a.figure else ""))
    emit(a, {"out": a.out, **summary, "light_results": rows}, "\n".join(lines))
    return 0


# -- the check's radiometric part ----------------------------------------------


def radiometric_check(a, rig, reference):
    """(passed, lines, rows) of the white-reference frames against ``reference``'s light intensities."""
    from contextlib import ExitStack

    from ..calibration.radiometry import WHITE_REFERENCE_ALBEDO, light_drift, light_radiometry
    from ..errors import ConfigError

    albedo = (reference.lights_radiometry or {}).get("reference_albedo", WHITE_REFERENCE_ALBEDO)
    with ExitStack() as stack:
        if a.sim:
            from ..rig.sim.dome import SimDome

            folder = _sim_white_folder(SimDome(rig), _frames_dir(a, stack), getattr(a, "seed", 0) + 1,
                                       drift=dict(a.sim_drift or []))
        elif a.white_frames:
            folder = Path(a.white_frames)
        else:
            raise ConfigError("calibrate check --radiometry: give --white-frames FOLDER or --sim")
        frames = white_frames_from_folder(folder, [c.id for c in reference.cameras])
    res = light_radiometry(frames, reference, albedo)
    drift = light_drift(reference, res, rig.check.max_light_drift_percent)
    lines = [d.line() for d in drift]
    if not reference.lights_radiometry:
        lines.append("note: the reference holds no measured light intensities (btfkit calibrate radiometry): "
                     "compared with its nominal ones")
    passed = all(d.passed for d in drift)
    lines.append(f"lights {'PASSED' if passed else 'FAILED'} (limit {rig.check.max_light_drift_percent:g} %)")
    return passed, lines, [vars(d) for d in drift]
