"""``btfkit calibrate``: boards, intrinsics, dome, lights and the pre-measurement check.

Each action takes image files or, with ``--sim``, renders them on the
simulated dome of the rig file; each writes its file (intrinsics,
calibration, report) and prints a short summary.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .output import add_json, emit
from .overwrite import add_force, refusal, staged_folder, write_calibration_output

__all__ = ["register"]


def register(sub) -> None:
    """Add this group's parsers to the top-level subparsers ``sub``."""
    c = sub.add_parser("calibrate", help="calibration boards, intrinsics, dome, lights and the pre-measurement check")
    cs = c.add_subparsers(dest="calibrate_command", required=True, metavar="ACTION")
    b = cs.add_parser("board", help="write the rig's ChArUco board as PNG and PDF at exact scale")
    b.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    b.add_argument("--out", required=True, help="output path without extension")
    b.add_argument("--dpi", type=int, default=600, help="resolution of the PNG (default 600)")
    add_force(b, "a board file")
    add_json(b, "the files written and the board's size")
    b.set_defaults(run=_cmd_board)

    i = cs.add_parser("intrinsics", help="calibrate a camera from board images (or --sim) into an intrinsics file")
    i.add_argument("images", nargs="*", help="board images of one camera")
    i.add_argument("--camera", default=None, help="camera id (default 'camera'; with --sim: all cameras)")
    i.add_argument("--out", required=True, help="intrinsics JSON; an existing file keeps its other cameras")
    i.add_argument("--sim", action="store_true", help="render board views on the simulated dome instead")
    i.add_argument("--views", type=int, default=8, help="with --sim: board views per camera")
    i.add_argument("--seed", type=int, default=0, help="with --sim: seed of the views and their noise")
    i.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    i.add_argument("--model", default="auto", help="lens model: auto (chosen by held-out views), pinhole, "
                                                   "radial, rational …; see docs/calibration.md")
    add_force(i, "a camera's intrinsics in --out (other cameras' are kept; adding one keeps a dated backup)")
    add_json(i, "each camera's intrinsics record")
    i.set_defaults(run=_cmd_intrinsics)

    d = cs.add_parser("dome", help="camera poses in the dome frame from board frames on the holder")
    d.add_argument("folder", nargs="?", help="FOLDER/<camera>/<frame>.<ext>, frame 0 the reference placement")
    d.add_argument("--intrinsics", nargs="*", default=[], help="intrinsics file(s) (with --sim: default, calibrate them too)")
    d.add_argument("--out", required=True, help="calibration JSON")
    d.add_argument("--sim", action="store_true", help="render the frames on the simulated dome instead")
    d.add_argument("--views", type=int, default=8, help="with --sim and no intrinsics: board views per camera")
    d.add_argument("--seed", type=int, default=0, help="with --sim: seed of the frames and their noise")
    d.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    add_force(d, "a calibration at --out")
    add_json(d, "each camera's pose fit and its uncertainty")
    d.set_defaults(run=_cmd_dome)

    l = cs.add_parser("lights", help="refine light positions from mirror-sphere highlights")
    l.add_argument("folder", nargs="?", help="FOLDER/<light>/<camera>.<ext>")
    l.add_argument("--calibration", required=True, help="calibration JSON whose lights are refined")
    l.add_argument("--out", required=True, help="calibration JSON written with the refined lights")
    l.add_argument("--sphere-radius-m", type=float, default=0.012, help="mirror sphere radius, metres (default 0.012)")
    l.add_argument("--sphere-centre-m", type=_vec3, default=None, help="X,Y,Z (default: resting on the sample centre)")
    l.add_argument("--prior-sigma-m", type=float, default=0.01, help="1-σ of the calibration's positions")
    l.add_argument("--pixel-sigma", type=float, default=0.1, help="1-σ of a highlight centroid, pixels")
    l.add_argument("--sim", action="store_true", help="render the sphere on the simulated dome instead")
    l.add_argument("--lights", default=None, help="with --sim: comma-separated light ids (default: all)")
    l.add_argument("--seed", type=int, default=0, help="with --sim: seed of the highlights' noise")
    l.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    add_force(l, "a calibration at --out other than --calibration (--out = --calibration keeps a dated backup)")
    add_json(l, "each light's refined position and its uncertainty")
    l.set_defaults(run=_cmd_lights)

    k = cs.add_parser("check", help="compare a reference calibration with the rig now; exit 0 only on pass")
    k.add_argument("--reference", required=True, help="calibration JSON")
    k.add_argument("images", nargs="*", help="CAMERA=IMAGE pairs, one per camera (default: capture on the rig)")
    k.add_argument("--sim", action="store_true", help="render the board on the simulated dome instead")
    k.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    k.add_argument("--report", default=None, help="folder for the HTML report")
    k.add_argument("--radiometry", action="store_true",
                   help="also check each light's output on the white reference against the reference's intensities")
    k.add_argument("--white-frames", default=None, help="with --radiometry: FOLDER/<light>/<camera>.<ext> and "
                                                        "FOLDER/off/<camera>.<ext> (default with --sim: rendered)")
    k.add_argument("--sim-drift", type=_drift, nargs="*", default=None, metavar="LIGHT=FACTOR",
                   help="with --sim --radiometry: scale these simulated lights' output")
    k.add_argument("--force", action="store_true",
                   help="replace the report of an earlier check in --report (refused without it, before the check)")
    add_json(k, "the verdict and every camera's figures")
    k.set_defaults(run=_cmd_check)

    from .radiometric import register as register_radiometric

    register_radiometric(cs)

    from .colour_chart import register as register_colour

    register_colour(cs)


def _log(msg: str) -> None:
    from ..progress import log

    log(msg)


def _progress(description: str, total: int):
    from ..progress import progress

    return progress(description, total)


def _vec3(text: str):
    import argparse

    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}")
    return v


def _drift(text: str):
    import argparse

    lid, _, factor = text.partition("=")
    try:
        f = float(factor)
    except ValueError:
        f = float("nan")
    if not lid or not f > 0:
        raise argparse.ArgumentTypeError(f"expected LIGHT=FACTOR with a factor > 0, got {text!r}")
    return lid, f


def _rig(path):
    from ..errors import ConfigError
    from ..pipeline import load_rig

    rig = load_rig(path)
    if rig.board is None:
        raise ConfigError(f"{path or '<embedded default rig>'}: board: no [board] table")
    return rig


def _intrinsics_line(cid, r) -> str:
    return (f"{cid}: model {r.model}, {r.n_views} views, RMS {r.rms_px:.3f} px, fx {r.K[0, 0]:.2f} fy {r.K[1, 1]:.2f} "
            f"cx {r.K[0, 2]:.2f} cy {r.K[1, 2]:.2f}, projection 1σ {r.projection_sigma_rms_px:.3f} px RMS "
            f"({r.projection_sigma_max_px:.3f} max)")


def _cmd_board(a) -> int:
    from ..calibration.board import write_board_pdf, write_board_png

    rig = _rig(a.rig)
    out = Path(a.out)
    with staged_folder(out.parent, a.force) as tmp:
        write_board_png(tmp / (out.name + ".png"), rig.board, dpi=a.dpi)
        write_board_pdf(tmp / (out.name + ".pdf"), rig.board)
    png, pdf = Path(a.out + ".png"), Path(a.out + ".pdf")
    emit(a, {"png": png, "pdf": pdf, "dpi": a.dpi, "board": rig.board.model_dump()},
         f"wrote {png} ({a.dpi} dpi) and {pdf}: print at 100 %")
    return 0


def _cmd_intrinsics(a) -> int:
    from ..calibration.detect import detect_board
    from ..calibration.intrinsics import calibrate_intrinsics
    from ..calibration.output import intrinsics_record
    from ..calibration.workflow import intrinsics_from_images, read_grey
    from ..errors import ConfigError
    from ..store.calibration import read_intrinsics, write_intrinsics

    rig = _rig(a.rig)
    results = {}
    if a.sim:
        if a.images:
            raise ConfigError("calibrate intrinsics: give images or --sim, not both")
        from ..rig.sim.calibration_scenes import intrinsics_views
        from ..rig.sim.dome import SimDome

        dome = SimDome(rig)
        ids = [a.camera] if a.camera else list(dome.cameras)
        for i, cid in enumerate(ids):
            if cid not in dome.cameras:
                raise ConfigError(f"--camera {cid!r}: the rig has cameras {', '.join(dome.cameras)}")
            _log(f"intrinsics of camera {cid} ({i + 1}/{len(ids)}): rendering {a.views} board views, "
                 "detecting the corners, calibrating ...")
            results[cid] = intrinsics_from_images(intrinsics_views(dome, rig.board, cid, a.views, seed=a.seed),
                                                  rig.board, model=a.model, name=cid)
    else:
        if not a.images:
            raise ConfigError("calibrate intrinsics: give board images or --sim")
        dets = []
        with _progress("detect (images)", len(a.images)) as up:
            for p in a.images:
                dets.append(detect_board(read_grey(p), rig.board, source=str(p)))
                up(len(dets))
        for d in dets:
            if not d.ok:
                (_log if a.json else print)(f"skipped {d.message}")
        cid = a.camera or "camera"
        _log(f"calibrating the intrinsics of {cid} from {sum(d.ok for d in dets)} views ...")
        results[cid] = calibrate_intrinsics(dets, model=a.model, name=cid)
    had = read_intrinsics(a.out) if Path(a.out).exists() else []
    keep = [c for c in had if c.id not in results]
    records = [intrinsics_record(r, cid) for cid, r in results.items()]
    adding = len(keep) == len(had)  # only new cameras: an update of the file in place, with a backup
    for note in write_calibration_output(a.out, lambda tmp: write_intrinsics(tmp, keep + records), a.force,
                                         updated=a.out if adding else None):
        print(f"btfkit: note: {note}", file=sys.stderr)
    emit(a, {"out": a.out, "cameras": records},
         "\n".join([_intrinsics_line(cid, r) for cid, r in results.items()] + [f"wrote {a.out}"]))
    return 0


def _load_intrinsics(paths) -> dict:
    from ..calibration.output import intrinsics_from_record
    from ..store.calibration import read_intrinsics

    return {rec.id: intrinsics_from_record(rec) for p in paths for rec in read_intrinsics(p)}


def _cmd_dome(a) -> int:
    from ..calibration.extrinsics import calibrate_dome, texel_grid_points
    from ..calibration.output import calibration_from_results, nominal_lights
    from ..calibration.workflow import dome_detections, dome_detections_from_folder, intrinsics_from_images
    from ..errors import ConfigError
    from ..geometry import SampleGrid
    from ..store.calibration import write_calibration

    rig = _rig(a.rig)
    grid = SampleGrid(rig.sample.rows, rig.sample.cols, rig.sample.pitch_m)
    intr = _load_intrinsics(a.intrinsics)
    dome = None
    if a.sim:
        if a.folder:
            raise ConfigError("calibrate dome: give a folder or --sim, not both")
        from ..rig.sim.calibration_scenes import dome_board_views, intrinsics_views
        from ..rig.sim.dome import SimDome

        dome = SimDome(rig)
        for i, cid in enumerate(dome.cameras):
            if cid not in intr:
                _log(f"intrinsics of camera {cid} ({i + 1}/{len(dome.cameras)}): rendering {a.views} board views, "
                     "calibrating ...")
                intr[cid] = intrinsics_from_images(intrinsics_views(dome, rig.board, cid, a.views, seed=a.seed),
                                                   rig.board, name=cid)
                (_log if a.json else print)(_intrinsics_line(cid, intr[cid]))
        _log(f"rendering the board in its dome placements on {len(dome.cameras)} cameras ...")
        views = dome_board_views(dome, rig.board, seed=a.seed)
        dets = {}
        with _progress("detect (cameras)", len(views)) as up:
            for cid, per in views.items():  # one camera at a time, for the progress line
                dets.update(dome_detections({cid: per}, rig.board, intr))
                up(len(dets))
    else:
        if not a.folder:
            raise ConfigError("calibrate dome: give the image folder or --sim")
        if not intr:
            raise ConfigError("calibrate dome: give the cameras' intrinsics files (--intrinsics FILE…)")
        _log(f"detecting the board in the images of {a.folder} ...")
        dets = dome_detections_from_folder(a.folder, rig.board, intr)
    for per in dets.values():
        for d in per.values():
            if not d.ok:
                (_log if a.json else print)(f"skipped {d.message}")
    n_views = sum(d.ok for per in dets.values() for d in per.values())
    _log(f"bundle adjustment: {len(dets)} cameras, {n_views} board views ...")
    res = calibrate_dome(dets, intr, rig.board, grid)
    serials = {c.id: c.serial for c in rig.cameras}
    cal = calibration_from_results(res, grid, nominal_lights(rig), serials=serials,
                                   radiometric={c: dome.radiometric(c) for c in res.cameras} if dome else None,
                                   source="btfkit calibrate dome" + (" --sim" if a.sim else ""))
    for note in write_calibration_output(a.out, lambda tmp: write_calibration(tmp, cal), a.force):
        print(f"btfkit: note: {note}", file=sys.stderr)
    pts = texel_grid_points(grid)
    lines, rows = [], {}
    for cid, r in res.cameras.items():
        rows[cid] = {"frames": r.n_frames, "rms_px": r.rms_px, "texel_sigma_max_px": r.projection_sigma_max_px,
                     "centre_sigma_mm": r.centre_sigma_mm, "rotation_sigma_deg": r.rotation_sigma_deg}
        line = (f"{cid}: {r.n_frames} frames, RMS {r.rms_px:.3f} px, texel grid 1σ {r.projection_sigma_max_px:.3f} px max, "
                f"centre 1σ {r.centre_sigma_mm:.3f} mm, orientation 1σ {r.rotation_sigma_deg:.4f}°")
        if dome is not None:
            import numpy as np

            err = np.linalg.norm(r.camera.project(pts) - dome.cameras[cid].project(pts), axis=1).max()
            rows[cid]["texel_error_vs_truth_px"] = float(err)
            line += f", texel error vs truth {err:.3f} px"
        lines.append(line)
    lines.append(f"wrote {a.out} (lights: the rig's nominal positions; refine them with `btfkit calibrate lights`)")
    emit(a, {"out": a.out, "cameras": rows}, "\n".join(lines))
    return 0


def _cmd_lights(a) -> int:
    import numpy as np

    from ..calibration.workflow import highlights_from_folder, highlights_from_images, refine_lights
    from ..errors import ConfigError
    from ..store.calibration import read_calibration, write_calibration

    cal = read_calibration(a.calibration)
    radius = float(a.sphere_radius_m)
    if not radius > 0:
        raise ConfigError(f"--sphere-radius-m {a.sphere_radius_m}: must be > 0")
    centre = np.array(a.sphere_centre_m if a.sphere_centre_m is not None else (0.0, 0.0, radius))
    dome = None
    if a.sim:
        if a.folder:
            raise ConfigError("calibrate lights: give a folder or --sim, not both")
        from ..rig.sim.dome import SimDome

        dome = SimDome(_rig(a.rig))
        ids = a.lights.split(",") if a.lights else list(dome.lights)
        for lid in ids:
            if lid not in dome.lights:
                raise ConfigError(f"--lights: the rig has no light {lid!r}")
        from ..rig.sim.calibration_scenes import mirror_sphere_views

        _log(f"rendering the mirror sphere under {len(ids)} lights on {len(dome.cameras)} cameras ...")
        highlights = highlights_from_images(mirror_sphere_views(dome, ids, centre, radius, seed=a.seed))
    else:
        if not a.folder:
            raise ConfigError("calibrate lights: give the image folder or --sim")
        _log(f"finding the highlights in the images of {a.folder} ...")
        highlights = highlights_from_folder(a.folder)
    before = {l.id: l.position for l in cal.lights}
    _log(f"refining {len(highlights)} light positions ...")
    new, results = refine_lights(cal, highlights, centre, radius, prior_sigma_m=a.prior_sigma_m, pixel_sigma=a.pixel_sigma)
    for note in write_calibration_output(a.out, lambda tmp: write_calibration(tmp, new), a.force,
                                         updated=a.calibration):
        print(f"btfkit: note: {note}", file=sys.stderr)
    lines, rows = [], {}
    for lid, r in results.items():
        shift = 1000 * float(np.linalg.norm(r.position - before[lid]))
        rows[lid] = {"position_m": r.position, "sigma_mm": r.sigma_mm, "shift_mm": shift,
                     "highlights": r.n_observations, "rms_px": r.rms_px}
        line = (f"{lid}: {shift:.2f} mm from the input calibration's position, 1σ {r.sigma_mm:.2f} mm, "
                f"{r.n_observations} highlights, RMS {r.rms_px:.3f} px")
        if dome is not None:
            err = 1000 * float(np.linalg.norm(r.position - np.asarray(dome.lights[lid].position)))
            rows[lid]["error_vs_truth_mm"] = err
            line += f", remaining error vs truth {err:.2f} mm"
        lines.append(line)
    lines.append(f"wrote {a.out}")
    emit(a, {"out": a.out, "lights": rows}, "\n".join(lines))
    return 0


def _cmd_check(a) -> int:
    from ..calibration.check import check_calibration, check_rig, write_check_report
    from ..calibration.detect import detect_board
    from ..calibration.workflow import read_grey
    from ..errors import ConfigError
    from ..store.calibration import read_calibration

    if a.report and (Path(a.report) / "index.html").exists() and not a.force:
        raise refusal(a.report, "holds the report of an earlier check")
    rig = _rig(a.rig)
    if a.sim and a.images:
        raise ConfigError("calibrate check: give CAMERA=IMAGE pairs or --sim, not both")
    if a.radiometry and not (a.sim or a.white_frames):
        raise ConfigError("calibrate check --radiometry: give --white-frames FOLDER (or --sim)")
    if a.images:
        ref = read_calibration(a.reference)
        images = {}
        for pair in a.images:
            if "=" not in pair:
                raise ConfigError(f"{pair}: expected CAMERA=IMAGE")
            cid, path = pair.split("=", 1)
            images[cid] = read_grey(path)
        dets = {c: detect_board(img, rig.board, source=c) for c, img in images.items()}
        res = check_calibration(ref, dets, rig.board, rig.check)
        if a.report:
            write_check_report(res, ref, a.report, reference_name=a.reference)
    elif a.sim:
        from ..rig.sim.dome import SimDome

        read_calibration(a.reference)  # a bad reference fails before the work starts
        _log(f"checking the simulated rig's {len(rig.cameras)} cameras against {a.reference} ...")
        res = check_rig(rig, a.reference, out_dir=a.report, dome=SimDome(rig))
    else:
        from ..rig.connect import connect_rig

        read_calibration(a.reference)  # a bad reference fails before the rig is opened
        from ..rig.sim.devices import start_simulator

        with connect_rig(rig, simulator=start_simulator) as links:
            _log(f"checking the rig's {len(links.cameras)} cameras against {a.reference} ...")
            res = check_rig(rig, a.reference, out_dir=a.report, links=links)
    text = res.lines() + ([f"report {a.report}/index.html"] if a.report else [])
    cams = [{k: v for k, v in vars(c).items() if k != "texel_displacement"} for c in res.cameras]
    passed, lights = res.passed, None
    if a.radiometry:
        from .radiometric import radiometric_check

        lights_passed, lines, lights = radiometric_check(a, rig, read_calibration(a.reference))
        passed = passed and lights_passed
        text += lines + [f"check {'PASSED' if passed else 'FAILED'} (cameras and lights)"]
    emit(a, {"passed": passed, "cameras": cams, "lights": lights,
             "report": f"{a.report}/index.html" if a.report else None}, "\n".join(text))
    return 0 if passed else 1
