"""``btfkit calibrate colour``: each camera's colour transform from a
photographed colour chart (:mod:`btfkit.calibration.colour`).

Raw images are read as the cube builder reads them
(:func:`btfkit.processing.raw.decode_raw`: half-size linear camera RGB, DN
above black); with ``--sim`` the simulated dome renders the chart
spectrally (:mod:`btfkit.rig.sim.spectral`) into DNG files that are read
back the same way.
"""

from __future__ import annotations

import sys

import tempfile
from pathlib import Path

import numpy as np

from .output import add_json, emit
from .overwrite import add_force, write_calibration_output

__all__ = ["register"]


def _corners(text: str):
    import argparse

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 8:
        raise argparse.ArgumentTypeError(f"expected X1,Y1,…,X4,Y4 (8 numbers, pixels), got {text!r}")
    return np.array(v).reshape(4, 2)


def register(cs) -> None:
    """Add ``colour`` to the ``calibrate`` subparsers ``cs``."""
    from ..calibration.colour import DEFAULT_REFERENCE

    c = cs.add_parser("colour", help="each camera's colour transform from a ColorChecker (24 patches) on the holder")
    c.add_argument("images", nargs="*", help="raw images of the chart from one camera (averaged)")
    c.add_argument("--camera", default=None, help="the camera the images are from (default: the calibration's only one)")
    c.add_argument("--light", default=None, help="the light the chart was lit by: its intensity and the irradiance "
                                                 "at each patch are divided out (default: none)")
    c.add_argument("--corners", type=_corners, default=None, metavar="X1,Y1,…,X4,Y4",
                   help="the patch area's outer corners in full-resolution pixels (top-left of 'dark skin', then "
                        "clockwise) instead of finding the chart's markers")
    c.add_argument("--calibration", default=None, help="calibration JSON the colour is added to (with --sim: default "
                                                       "the simulator's geometry and nominal lights)")
    c.add_argument("--out", required=True, help="calibration JSON written with the colour section")
    c.add_argument("--figure", default=None, help="PNG of swatches and scores (default: beside --out, one per camera)")
    c.add_argument("--working-space", default="sRGB", choices=["sRGB", "ACEScg"], help="target linear RGB space")
    c.add_argument("--reference", default=DEFAULT_REFERENCE, help="the chart's reference values in colour-science's "
                                                                  f"CCS_COLOURCHECKERS (default {DEFAULT_REFERENCE!r})")
    c.add_argument("--method", default="auto", help="auto (the lowest held-out mean CIEDE2000), or a method's label")
    c.add_argument("--sim", action="store_true", help="render the chart on the simulated dome instead")
    c.add_argument("--cameras", default=None, help="with --sim: comma-separated camera ids (default: all)")
    c.add_argument("--chart-offset-mm", default="0,0", help="with --sim: X,Y shift of the chart on the holder")
    c.add_argument("--frames", default=None, help="with --sim: keep the DNG frames in this folder")
    c.add_argument("--seed", type=int, default=0, help="with --sim: seed of the frames' noise")
    c.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    add_force(c, "a calibration at --out other than --calibration (--out = --calibration keeps a dated backup)")
    add_json(c, "each camera's chosen transform and every method's CIEDE2000")
    c.set_defaults(run=_cmd_colour)


def _log(msg: str) -> None:
    from ..progress import log

    log(msg)


def _chart_rgb(paths, layout, corners, names):
    """Mean patch RGB (DN/s) over the images of one camera, and the last samples."""
    from ..calibration.colour import locate_chart, sample_patches
    from ..processing.options import ProcessingOptions
    from ..processing.raw import decode_raw

    margin = ProcessingOptions().saturation_margin
    got = []
    for p in paths:
        raw = decode_raw(p, saturation_fraction=margin)
        half = None if corners is None else (np.asarray(corners) - 0.5) / 2.0  # full → half-size pixels
        H, how = locate_chart(raw.rgb, layout, half, source=str(p))
        s = sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s or float("nan"), H, layout,
                           names, source=str(p))
        s.located = how
        got.append(s)
    mean = np.mean([s.rgb for s in got], axis=0)
    return mean, got[-1]


def _sim_frames(a, rig, folder: Path):
    """{camera: [DNG path]} of the chart rendered on the simulated dome, and the light."""
    from ..errors import ConfigError
    from ..rig.sim.dome import SimDome
    from ..rig.sim.spectral import chart_shots

    dome = SimDome(rig, seed=a.seed)
    ids = a.cameras.split(",") if a.cameras else list(dome.cameras)
    for cid in ids:
        if cid not in dome.cameras:
            raise ConfigError(f"--cameras: the rig has no camera {cid!r}")
    light = a.light or min(dome.lights, key=lambda lid: -np.asarray(dome.lights[lid].position, float)[2]
                           / np.linalg.norm(dome.lights[lid].position))
    if light not in dome.lights:
        raise ConfigError(f"--light: the rig has no light {light!r}")
    try:
        dx, dy = (float(v) / 1000.0 for v in a.chart_offset_mm.split(","))
    except ValueError:
        raise ConfigError(f"--chart-offset-mm {a.chart_offset_mm!r}: expected X,Y in millimetres") from None
    _log(f"rendering the colour chart under light {light} on {len(ids)} cameras (spectral) ...")
    shots = chart_shots(dome, light, ids, centre=(dx, dy))
    out = {}
    for cid, shot in shots.items():
        p = folder / f"chart_{cid}.dng"
        p.write_bytes(shot.dng)
        out[cid] = [p]
    return out, light, dome


def _calibration(a, dome):
    from ..errors import ConfigError
    from ..store.calibration import read_calibration

    if a.calibration:
        return read_calibration(a.calibration)
    if dome is None:
        raise ConfigError("calibrate colour: give --calibration FILE (the calibration the colour is added to)")
    cal = dome.true_calibration()
    for lc in cal.lights:  # what `calibrate dome` gives: the rig's nominal intensities
        lc.intensity = np.asarray(dome.lights[lc.id].intensity, float)
    cal.source = "simulator geometry, nominal lights"
    return cal


def _file_matrix(path, working_space: str):
    """The raw file's own camera → working-space matrix (DNG ColorMatrix or
    LibRaw's table, as processing would take it), or None without one."""
    from ..errors import DataError
    from ..processing.colour import colour_transform_for
    from ..processing.raw import decode_raw

    try:
        return colour_transform_for(decode_raw(path), working_space)[0]
    except DataError:
        return None


def _neutral(path) -> np.ndarray:
    """The file's AsShotNeutral (DNG), else (1, 1, 1)."""
    from ..processing.colour import read_dng_colour

    tags = read_dng_colour(path)
    n = None if tags is None else tags.as_shot_neutral
    return np.ones(3) if n is None else np.asarray(n, dtype=np.float64)


def _table(cid: str, fit, baseline=None) -> list[str]:
    lines = [f"{cid}: CIEDE2000 of every method (held out = leave-one-out; * chosen)",
             f"  {'method':40s} {'fit med':>8s} {'held mean':>10s} {'median':>7s} {'max':>6s}  exposure-invariant"]
    for s in fit.scores:
        mark = "*" if s is fit.chosen else " "
        lines.append(f"{mark} {s.candidate.label:40s} {np.median(s.fit):8.2f} {s.held_out.mean():10.2f} "
                     f"{np.median(s.held_out):7.2f} {s.held_out.max():6.2f}  {'yes' if s.candidate.scale_invariant else 'no'}")
    if baseline is not None:
        own = "the raw file's own matrix (no chart)"
        lines.append(f"  {own:40s} {np.median(baseline):8.2f} {'':10s} {'':7s} "
                     f"{baseline.max():6.2f}  yes")
    c = fit.chosen
    lines.append(f"  chosen {c.candidate.label}: held-out CIEDE2000 mean {c.held_out.mean():.2f}, median "
                 f"{np.median(c.held_out):.2f}, max {c.held_out.max():.2f} (patch {int(np.argmax(c.held_out)) + 1}); "
                 f"white balance R {c.white_balance[0]:.4f} G 1 B {c.white_balance[2]:.4f}")
    return lines


def _cmd_colour(a) -> int:
    from ..calibration.colour import (colour_record, fit_colour, normalise_samples, patch_names, score_matrix,
                                     write_colour_figure)
    from ..errors import ConfigError
    from ..geometry.colour_chart import ColourChartLayout
    from ..pipeline import load_rig
    from ..store.calibration import write_calibration

    names = patch_names(a.reference)
    layout = ColourChartLayout()
    with tempfile.TemporaryDirectory(prefix="btfkit-chart-") as tmp:
        dome = None
        if a.sim:
            if a.images:
                raise ConfigError("calibrate colour: give images or --sim, not both")
            folder = Path(a.frames) if a.frames else Path(tmp)
            folder.mkdir(parents=True, exist_ok=True)
            frames, light, dome = _sim_frames(a, load_rig(a.rig), folder)
        else:
            if not a.images:
                raise ConfigError("calibrate colour: give raw images of the chart or --sim")
            light = a.light
        cal = _calibration(a, dome)
        if not a.sim:
            cid = a.camera or (cal.cameras[0].id if len(cal.cameras) == 1 else None)
            if cid is None:
                raise ConfigError(f"calibrate colour: --camera: which of {', '.join(c.id for c in cal.cameras)} "
                                  "took the images?")
            frames = {cid: list(a.images)}
        lc = cal.light(light) if light else None
        records, text, figures = {}, [], []
        for cid, paths in frames.items():
            cc = cal.camera(cid)
            rgb, last = _chart_rgb(paths, layout, a.corners, names)
            last.rgb = rgb
            cam_rgb = normalise_samples(last, cc.camera, cc.radiometric, lc.position if lc else None,
                                        lc.intensity if lc else None)
            _log(f"{cid}: chart found from {last.located}; fitting {cid}'s colour ...")
            fit = fit_colour(cam_rgb, reference=a.reference, working_space=a.working_space, method=a.method)
            own = _file_matrix(paths[0], a.working_space)
            # the file's matrix acts on white-balanced camera RGB: the file's own neutral divides first
            baseline = None if own is None else score_matrix(
                cam_rgb / _neutral(paths[0]), own, reference=a.reference, working_space=a.working_space)
            fig = a.figure if (a.figure and len(frames) == 1) else str(
                Path(a.figure or a.out).with_suffix("")) + f".colour-{cid}.png"
            figures.append((fig, fit, cid))  # written with the calibration (after its check)
            records[cid] = colour_record(fit, light=light, images=[str(p) for p in paths] if not a.sim else [],
                                         located=last.located, figure=fig)
            if baseline is not None:
                records[cid]["raw_file_matrix"] = {"mean": float(baseline.mean()), "median": float(np.median(baseline)),
                                                   "max": float(baseline.max())}
            text += _table(cid, fit, baseline) + [f"  figure {fig}"]
    section = dict(cal.colour or {})
    section["cameras"] = {**section.get("cameras", {}), **records}
    cal.colour = section
    for note in write_calibration_output(a.out, lambda tmp: write_calibration(tmp, cal), a.force,
                                         updated=a.calibration):
        print(f"btfkit: note: {note}", file=sys.stderr)
    for fig, fit, cid in figures:
        write_colour_figure(fig, fit, title=f"{cid}: ")
    text.append(f"wrote {a.out} (colour section: {', '.join(records)}); process with colour_matrix = \"calibration\"")
    emit(a, {"out": a.out, "light": light, "cameras": records}, "\n".join(text))
    return 0
