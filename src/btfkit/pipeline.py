"""Whole-pipeline runs that tie the stages together (used by the CLI).

``run_demo`` is the main job on the embedded simulated dome: capture a
session, process it into a cube, fit it, render a preview, and compare
everything with the simulator's ground truth.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .progress import log, progress
from .config import ExposureConfig, RigConfig, SessionPlan, default_rig, load_toml
from .errors import BtfkitError, ConfigError, DataError
from .store.atomic import atomic_write_json, atomic_write_text, exclusive_lock

__all__ = ["load_rig", "capture_session", "pre_session_check", "post_session_run", "run_demo", "format_summary",
           "demo_plan", "evaluate_against_truth", "TruthComparison", "sim_radiometric_calibration",
           "sim_colour_calibration", "compare_calibrations"]


def load_rig(path=None) -> RigConfig:
    """A rig file (default: the embedded simulated dome), its relative paths taken from its folder."""
    return default_rig() if path is None else load_toml(path, RigConfig).with_base(Path(path).parent)


def demo_plan() -> SessionPlan:
    """Every camera and light; auto exposure: a 1/60 s preview, then brackets
    4 stops apart while more than 0.1 % of the sample is saturated, down to
    the cameras' shortest exposure."""
    return SessionPlan(
        sample_id="sim-demo",
        notes="btfkit demo on the embedded simulated dome",
        exposure=ExposureConfig(mode="auto", brackets_s=[1.0 / 60.0], step_stops=4.0),
    )


def link_options(plan: SessionPlan) -> dict:
    """Camera-link settings from a plan's fault policy."""
    f = plan.faults
    return dict(timeout_s=f.operation_timeout_s, capture_timeout_s=f.capture_timeout_s, capture_retries=f.capture_retries,
                reconnect_retries=f.reconnect_retries, reconnect_backoff_s=f.reconnect_backoff_s,
                corrupt_retries=f.corrupt_retries)


def capture_session(rig: RigConfig | None, plan: SessionPlan | None, out, *, resume=False, seed=None, dome=None,
                    wire=None, free_bytes=None, sim_faults=None):
    """Run ``plan`` on the devices of ``rig`` through their wires into the dataset ``out``.

    PTP over USB or PTP/IP, lights over a serial port; simulated devices are
    started for entries marked ``sim``.  At the start the rig's current
    calibration is copied into the dataset (``calibration.json``); on a
    simulated dome the simulator's exact calibration goes to
    ``sim-truth/calibration.json``, for scoring, and stands in as the current
    one only where the rig names ``"sim-truth"`` or no calibration (see
    :func:`btfkit.rig.session.install_calibration`).  The session report is
    written into the dataset either way.

    Parameters
    ----------
    rig : RigConfig or None
    plan : SessionPlan or None
        Both may be None with ``resume``.
    out : path
        The dataset folder.
    resume : bool
        Continue the unfinished session at ``out`` with the rig and plan it
        was started with.
    seed : int, optional
        The simulator's seed.
    dome : SimDome, optional
        A simulated dome to use instead of starting one.
    wire : str, optional
        "usb" or "ptpip" for the simulated cameras.
    free_bytes : callable, optional
        ``free_bytes(path)``: the bytes free where the dataset is (default: the disk's).
    sim_faults : dict, optional
        Inject random faults into the simulated devices (see
        :class:`~btfkit.rig.sim.faults.FaultInjector`).

    Returns
    -------
    SessionReport
    """
    from .rig.connect import connect_rig
    from .rig.sim.devices import start_simulator
    from .rig.session import plan_of_dataset, run_session
    from .rig.session_report import format_report, report_dict, write_session_report
    from .store.calibration import write_calibration
    from .store.dataset import open_dataset

    if resume:
        rig, plan = plan_of_dataset(open_dataset(out))
    with exclusive_lock(out, "capture session"), \
            connect_rig(rig, wire=wire, seed=seed, dome=dome, link_options=link_options(plan), sim_faults=sim_faults,
                        simulator=start_simulator) as links:
        def on_end(report):
            # also after a failure or Ctrl-C: the report says what there is and how to resume
            report.link_stats = {cid: link.stats for cid, link in links.cameras.items()}
            write_session_report(report)
            log(format_report(report_dict(report)))

        truth = None
        if links.sim is not None:
            def truth(path):
                write_calibration(path, links.sim.dome.true_calibration())

        with progress("capture (camera, light) pairs") as up:
            report = run_session(rig, plan, out, links.cameras, links.lights, resume=resume,
                                 progress=lambda d, t, _l: up(d, t), free_bytes=free_bytes, on_end=on_end,
                                 write_sim_truth=truth)
    return report


def pre_session_check(rig: RigConfig, plan: SessionPlan, *, report_dir=None):
    """May this session start?  (The scheduler's pre-session hook.)

    With no ``reference_calibration`` in the plan there is nothing to check
    and the session proceeds.  With one, the calibration check
    (:func:`btfkit.calibration.check.check_rig`) takes a frame of the
    calibration board on the sample holder with every camera and compares
    it with the reference by what it projects; the session proceeds only if
    every camera passes, and is held otherwise, with the failing cameras
    named and the HTML report's path.

    ``report_dir`` (the scheduler passes ``SESSION/checks``; default
    ``<reference dir>/checks``) receives the self-contained HTML report
    (``index.html``: the reference's path, date and sha256, the limits, a
    row per camera, the figures embedded) and ``check.json`` (the same
    facts for programs).
    """
    from .rig.schedule import Verdict

    if not plan.reference_calibration:
        return Verdict(True, "no reference calibration in the plan: no check")
    reference = Path(plan.reference_calibration)
    if not reference.is_file():
        return Verdict(False, f"reference calibration {reference} not found")
    from .calibration.check import check_rig
    from .rig.connect import connect_rig
    from .rig.sim.devices import start_simulator

    out = Path(report_dir) if report_dir is not None else reference.parent / "checks"
    try:
        if all(c.transport == "sim" for c in rig.cameras):
            from .rig.sim.dome import SimDome

            result = check_rig(rig, reference, out_dir=out, dome=SimDome(rig))  # the simulator renders the board
        else:
            with connect_rig(rig, simulator=start_simulator) as links:
                result = check_rig(rig, reference, out_dir=out, links=links)
    except BtfkitError as exc:
        return Verdict(False, f"calibration check could not run: {exc}")
    from .calibration.check import reference_facts

    def num(x):  # a camera that saw too few corners has no numbers (NaN): null in JSON
        return float(x) if np.isfinite(x) else None

    atomic_write_json(out / "check.json", {
        "passed": result.passed, "reference": reference_facts(reference), "limits": rig.check.model_dump(mode="json"),
        "cameras": [{"id": c.id, "passed": c.passed, "texel_max_px": num(c.texel_max_px),
                     "texel_rms_px": num(c.texel_rms_px), "corner_rms_px": num(c.corner_rms_px),
                     "rotation_deg": num(c.rotation_deg), "translation_mm": num(c.translation_mm),
                     "corners": c.n_corners, "reasons": c.reasons}
                    for c in result.cameras]})
    failed = [c.id for c in result.cameras if not c.passed]
    report = str(out / "index.html") if (out / "index.html").exists() else None
    if failed:
        return Verdict(False, f"calibration check failed for camera(s) {', '.join(failed)}"
                       + (f" (report: {report})" if report else ""), report)
    return Verdict(True, f"calibration check passed for {len(result.cameras)} cameras", report)


def post_session_run(session_dir, *, out_dir, config=None, scheduler=None) -> dict:
    """What a plan's ``[post] run = true`` does after its capture completed:
    :func:`btfkit.run.run_pipeline` on the session (process, fit, renders,
    report) into ``out_dir``; returns its summary."""
    from .run import run_pipeline

    log(f"btfkit run {session_dir} --out {out_dir}" + (f" --config {config}" if config else "")
        + (f" --scheduler {scheduler}" if scheduler else ""))
    return run_pipeline(session_dir, out_dir, config=config, scheduler=scheduler)


def _rel_rmse(a, b, valid):
    d = (a - b)[valid]
    ref = b[valid]
    if ref.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(ref**2)))


def _error_map_png(path, rel_map, regions):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(8, 3.6))
    im = ax[0].imshow(rel_map, cmap="magma", vmin=0)
    ax[0].set_title("fit vs ground truth: relative RMSE per texel")
    fig.colorbar(im, ax=ax[0], shrink=0.8)
    ax[1].imshow(regions, cmap="tab10", vmin=0, vmax=9)
    ax[1].set_title("material regions")
    for a_ in ax:
        a_.set_xlabel("col (u)")
        a_.set_ylabel("row (v)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


_DEMO_OUTPUTS = ("session", "cube.zarr", "fit", "preview.png", "error_map.png", "summary.json", "summary.txt")


def demo_inputs(rig_path, seed) -> dict:
    """What a demo's outputs depend on: the rig file's content (or the embedded rig) and the seed."""
    import hashlib

    rig = None if rig_path is None else hashlib.sha256(Path(rig_path).read_bytes()).hexdigest()
    return {"rig_sha256": rig, "seed": seed}


def _clear_demo_output(out: Path, inputs: dict, force: bool = False) -> None:
    """Make ``out`` ready for a demo: an earlier demo's outputs of the same
    ``inputs`` (or any, with ``force``) go, anything else is refused."""
    if out.exists() and any(out.iterdir()):
        if not (out / "summary.json").exists():
            raise DataError(f"{out}: exists and is not an earlier demo output (refusing to overwrite it)")
        try:
            old = json.loads((out / "summary.json").read_text()).get("inputs")
        except (OSError, ValueError, AttributeError):
            old = None
        if old != inputs and not force:
            why = "it records no inputs" if old is None else \
                ", ".join(k for k in inputs if old.get(k) != inputs[k]) + " differ"
            raise ConfigError(f"{out}: holds a demo of other inputs ({why}): --force replaces it")
        import shutil

        for name in _DEMO_OUTPUTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


@contextmanager
def _timed(timings: dict, key: str):
    t = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t


def _rel_rms(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) / max(np.sqrt(np.mean(b**2)), 1e-300))


@dataclass
class TruthComparison:
    """How a fit and its measurements compare with the simulator's ground truth."""

    errors: dict  # whole-cube relative RMSEs (fit and measurement vs truth, fit vs measurement), valid fraction
    parameters: dict  # region name → parameter errors of its interior texels
    per_texel: np.ndarray  # (rows, cols) relative RMSE of the fit vs truth; NaN off the regions' interiors


def evaluate_against_truth(data, valid, light_dirs, view_dirs, fitted, truth, regions) -> TruthComparison:
    """Compare a cube's values ``data`` (V, L, R, C, 3; ``valid`` (V, L, R, C)) and the parameters
    ``fitted`` with the true parameters ``truth`` of a material of ``regions`` (R, C), at the cube's
    per-texel directions ``light_dirs`` (L, R, C, 3) and ``view_dirs`` (V, R, C, 3).  Only the
    interior of each region counts (its border texels mix two materials).  Pure: no I/O."""
    from .reflectance import btf_value
    from .reflectance.materials import REGIONS, material_region_interior

    data = np.asarray(data, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    wi = np.asarray(light_dirs, dtype=np.float64)[None]  # (1, L, R, C, 3)
    wr = np.asarray(view_dirs, dtype=np.float64)[:, None]  # (V, 1, R, C, 3)
    gt = btf_value(truth, wi, wr, cos_included=True)
    model = btf_value(fitted, wi, wr, cos_included=True)
    interior = material_region_interior(regions, margin=1)
    vm3 = np.broadcast_to((valid & interior[None, None])[..., None], data.shape)
    per_texel = np.sqrt(np.sum(np.where(vm3, (model - gt) ** 2, 0), axis=(0, 1, 4)) /
                        np.maximum(np.sum(np.where(vm3, gt**2, 0), axis=(0, 1, 4)), 1e-300))
    errors = {
        "fit_vs_truth_rel_rmse": _rel_rmse(model, gt, vm3),
        "measured_vs_truth_rel_rmse": _rel_rmse(data, gt, vm3),
        "fit_vs_measured_rel_rmse": _rel_rmse(model, data, vm3),
        "valid_fraction": float(valid.mean()),
    }
    params = {}
    p, g = fitted, truth
    for rid, name in REGIONS.items():
        sel = (regions == rid) & interior
        if not sel.any():
            continue
        params[name] = {
            "texels": int(sel.sum()),
            "rho_d_rel_rmse": _rel_rms(p.rho_d[sel], g.rho_d[sel]),
            "rho_s_rel_rmse": _rel_rms(p.rho_s[sel], g.rho_s[sel]),
            "n_rel_rmse": _rel_rms(p.lobe_n[sel][:, 0], g.lobe_n[sel][:, 0]),
            "C_rmse": float(np.sqrt(np.mean((p.lobe_c[sel][:, 0] - g.lobe_c[sel][:, 0]) ** 2))),
            "rho_s_median_rel_err": float(np.median(np.abs(p.rho_s[sel] / g.rho_s[sel] - 1))),
            "n_median_rel_err": float(np.median(np.abs(p.lobe_n[sel][:, 0] / g.lobe_n[sel][:, 0] - 1))),
            "n_true_median": float(np.median(g.lobe_n[sel][:, 0])),
            "n_fit_median": float(np.median(p.lobe_n[sel][:, 0])),
        }
    return TruthComparison(errors, params, np.where(interior, per_texel, np.nan))


def _demo_process(out: Path, workers):
    """The demo session's raw frames → ``out/cube.zarr``."""
    from .processing.build import build_cube, noise_model_from_rig
    from .store.calibration import read_calibration, session_calibration_path
    from .store.dataset import open_dataset

    log("processing raw frames into the BTF cube ...")
    ds = open_dataset(out / "session")
    cal = read_calibration(session_calibration_path(out / "session"))
    gain, read_noise = noise_model_from_rig(ds.rig, cal)
    with progress("process (camera, light)") as up:
        return build_cube(ds, cal, out / "cube.zarr", gain_e_per_dn=gain, on_warning=log,
                          read_noise_dn=read_noise, workers=workers, progress=up)


def _demo_fit(out: Path, cube, workers):
    from .fitting.driver import fit_cube
    from .fitting.options import FitOptions

    log("fitting one Lafortune lobe per texel ...")
    with progress("fit (tiles)") as up:
        return fit_cube(cube, out / "fit", FitOptions(n_lobes=1, mode="accurate", cos_included=cube.cos_included),
                        workers=workers, progress=up)


def _demo_preview(path: Path, fit) -> None:
    from .viewer.render import render_plane, save_png

    log("rendering the preview (EGL) ...")
    # seen from −y (columns run left to right), lit from near the mirror
    # direction so the glossy band shows its highlight
    img = render_plane(fit.params, fit.pitch_m, view_theta=np.deg2rad(35.0), view_phi=np.deg2rad(270.0),
                       light_theta=np.deg2rad(30.0), light_phi=np.deg2rad(90.0), size=(512, 512))
    save_png(path, img, exposure="auto", tonemap="filmic")  # as btfkit render's previews: no highlight clipped


def _demo_calibration(out: Path, rig, dome) -> dict:
    """Which calibration the demo's cube was made with, and how far the simulated lights are from nominal."""
    from .store.dataset import open_dataset

    record = open_dataset(out / "session").manifest.get("calibration") or {}
    off = max(float(np.max(np.abs(dome.light_intensity[l.id] / np.asarray(l.intensity, float) - 1)))
              for l in rig.lights)
    return {"origin": record.get("origin"), "lights_off_nominal_percent": 100 * off}


def _demo_summary(out: Path, rig, cube, report, timings, comparison: TruthComparison, calibration: dict) -> dict:
    return {
        "out": str(out),
        "rig": rig.name,
        "calibration": calibration,
        "cameras": cube.n_views,
        "lights": cube.n_lights,
        "texels": [cube.rows, cube.cols],
        "frames": report.frames,
        "brackets": {lid: max(v.values()) for lid, v in report.brackets_per_light.items()},
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
        "errors": comparison.errors,
        "parameters": comparison.parameters,
        "outputs": {
            "session": str(out / "session"),
            "cube": str(out / "cube.zarr"),
            "fit_zarr": str(out / "fit" / "params.zarr"),
            "fit_exr": str(out / "fit" / "params.exr"),
            "preview": str(out / "preview.png"),
            "error_map": str(out / "error_map.png"),
            "summary": str(out / "summary.txt"),
        },
    }


def run_demo(out, *, rig_path=None, seed=None, workers=None, force=False) -> dict:
    """Simulate, process, fit and render; compare with the ground truth (:func:`evaluate_against_truth`).

    Parameters
    ----------
    out : path
        The output folder.
    rig_path : path, optional
        A rig TOML (default: the embedded simulated dome).
    seed : int, optional
        The simulator's seed (default: the rig's).
    workers : int, optional
    force : bool
        Replace an earlier demo of another rig or seed in ``out`` (refused without it).

    Returns
    -------
    dict
        The summary (also written to ``out/summary.json``).
    """
    from .rig.sim.dome import SimDome

    out = Path(out)
    inputs = demo_inputs(rig_path, seed)
    _clear_demo_output(out, inputs, force)
    rig = load_rig(rig_path)
    timings: dict = {}
    with _timed(timings, "capture_s"):
        wire = rig.sim.camera_wire if rig.sim is not None else "usb"
        log(f"capturing on the simulated dome (cameras: PTP over {'USB' if wire == 'usb' else 'PTP/IP'}, "
            "lights: serial pty) ...")
        dome = SimDome(rig, seed=seed)
        report = capture_session(rig, demo_plan(), out / "session", dome=dome)
    with _timed(timings, "process_s"):
        cube = _demo_process(out, workers)
    with _timed(timings, "fit_s"):
        fit = _demo_fit(out, cube, workers)
    with _timed(timings, "render_s"):
        _demo_preview(out / "preview.png", fit)
    comparison = evaluate_against_truth(cube.data[...], np.asarray(cube.mask[...]) == 0, cube.light_dirs,
                                        cube.view_dirs, fit.params, dome.material, dome.regions)
    _error_map_png(out / "error_map.png", comparison.per_texel, dome.regions)
    summary = _demo_summary(out, rig, cube, report, timings, comparison, _demo_calibration(out, rig, dome))
    summary["inputs"] = inputs
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.txt", format_summary(summary) + "\n")
    return summary


def format_summary(s: dict) -> str:
    lines = [
        f"btfkit demo on {s['rig']}: {s['cameras']} cameras × {s['lights']} lights, "
        f"{s['texels'][0]}×{s['texels'][1]} texels, {s['frames']} frames",
        "",
        "stage timings:",
    ]
    for k, v in s["timings_s"].items():
        lines.append(f"  {k[:-2]:<10} {v:8.2f} s")
    e, c = s["errors"], s.get("calibration") or {}
    if c.get("origin"):
        lines += ["", f"calibration: {c['origin']}; it holds what the lights emit "
                      f"(up to {c['lights_off_nominal_percent']:.1f} % off their nominal intensity in a channel)"]
    lines += [
        "",
        "BTF values, relative RMSE against the simulator's ground truth (region interiors, valid samples):",
        f"  measured cube vs truth   {e['measured_vs_truth_rel_rmse']:.4f}   (sensor noise + resampling)",
        f"  fitted model vs truth    {e['fit_vs_truth_rel_rmse']:.4f}",
        f"  fitted model vs measured {e['fit_vs_measured_rel_rmse']:.4f}",
        f"  valid samples            {100 * e['valid_fraction']:.1f} %",
        "",
        "recovered parameters (relative RMSE per region):",
        f"  {'region':<12} {'texels':>6} {'rho_d':>8} {'rho_s':>8} {'n':>8} {'C rmse':>8}  n true→fit (median), median |n error|",
    ]
    for name, p in s["parameters"].items():
        lines.append(
            f"  {name:<12} {p['texels']:>6} {p['rho_d_rel_rmse']:>8.4f} {p['rho_s_rel_rmse']:>8.4f} "
            f"{p['n_rel_rmse']:>8.4f} {p['C_rmse']:>8.4f}  {p['n_true_median']:.1f} → {p['n_fit_median']:.1f}, "
            f"{100 * p['n_median_rel_err']:.2f} %"
        )
    lines += ["", "brackets per light: " + ", ".join(f"{k}:{v}" for k, v in s["brackets"].items()), "", "outputs:"]
    for k, v in s["outputs"].items():
        lines.append(f"  {k:<10} {v}")
    return "\n".join(lines)


# -- nominal against calibrated: the same simulated session processed twice ----------------------


def sim_radiometric_calibration(dome, cal, folder, *, cameras=None, lights=None, seed: int = 0):
    """``cal`` with each light's intensity measured on the simulated white
    reference, as ``btfkit calibrate radiometry --sim`` does (frames through
    DNG files in ``folder``)."""
    from .calibration.radiometry import WHITE_REFERENCE_ALBEDO, calibration_with_radiometry, light_radiometry
    from .cli.radiometric import white_frames_from_folder, write_white_frames
    from .rig.sim.radiometric_scenes import white_reference_frames

    cams = list(dome.cameras) if cameras is None else list(cameras)
    write_white_frames(white_reference_frames(dome, lights, cams, seed=seed), folder)
    res = light_radiometry(white_frames_from_folder(folder, cams), cal, WHITE_REFERENCE_ALBEDO)
    return calibration_with_radiometry(cal, res, WHITE_REFERENCE_ALBEDO, source="calibrate radiometry --sim")


def sim_colour_calibration(dome, cal, light_id: str, folder, *, cameras=None):
    """``cal`` with each camera's colour chart fit (``colour`` section), the
    chart rendered from spectra under ``light_id`` and read on the scale of
    ``cal``'s intensity of that light, as ``btfkit calibrate colour --sim
    --light ID`` does."""
    from .calibration.colour import colour_record, fit_colour, locate_chart, normalise_samples, sample_patches
    from .geometry.colour_chart import ColourChartLayout
    from .processing.raw import decode_raw
    from .rig.sim.spectral import chart_shots

    layout, lc, records = ColourChartLayout(), cal.light(light_id), {}
    for cid, shot in chart_shots(dome, light_id, cameras).items():
        path = Path(folder) / f"chart_{cid}.dng"
        path.write_bytes(shot.dng)
        raw = decode_raw(path)
        s = sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s,
                           locate_chart(raw.rgb, layout, source=str(path))[0], layout)
        cc = cal.camera(cid)
        rgb = normalise_samples(s, cc.camera, cc.radiometric, lc.position, lc.intensity)
        records[cid] = colour_record(fit_colour(rgb), light=light_id)
    cal.colour = {"cameras": {**(cal.colour or {}).get("cameras", {}), **records}}
    return cal


def _cube_against_truth(cube, dome) -> dict:
    """Relative RMSE of the cube's values against the material's, and the
    median / 95th percentile CIEDE2000 of their reflectance factors π·value/cos θ_i
    (region interiors, valid samples)."""
    from .calibration.colour import delta_e_2000

    data, valid = np.asarray(cube.data[...], np.float64), np.asarray(cube.mask[...]) == 0
    c = evaluate_against_truth(data, valid, cube.light_dirs, cube.view_dirs, dome.material, dome.material,
                               dome.regions)
    from .reflectance import btf_value
    from .reflectance.materials import material_region_interior

    wi = np.asarray(cube.light_dirs, np.float64)[None]
    gt = btf_value(dome.material, wi, np.asarray(cube.view_dirs, np.float64)[:, None], cos_included=True)
    sel = valid & material_region_interior(dome.regions, margin=1)[None, None]
    cos = np.broadcast_to(wi[..., 2], sel.shape)[sel][:, None]
    de = delta_e_2000(np.pi * data[sel] / cos, np.pi * gt[sel] / cos)
    return {"rel_rmse": c.errors["measured_vs_truth_rel_rmse"], "delta_e_median": float(np.median(de)),
            "delta_e_p95": float(np.percentile(de, 95)), "samples": int(sel.sum())}


def compare_calibrations(rig: RigConfig, out, *, cameras=None, lights=None, chart_light=None, seed=None,
                         exposure_s=None) -> dict:
    """The same simulated session processed twice, each cube against the simulator's truth.

    ``nominal``: the simulator's geometry with the rig's nominal light
    intensities and the raw files' own colour matrices (``colour_matrix =
    "dng"``), what a dome calibrated for geometry alone gives; ``calibrated``:
    the lights measured on the white reference
    (:func:`sim_radiometric_calibration`) and, where the rig's ``[sim]
    spectral_camera`` puts a measured camera behind the dome (the camera
    the simulated chart is seen by), each camera's chart transform fitted
    under ``chart_light`` (default the light nearest the zenith)
    (:func:`sim_colour_calibration`, ``colour_matrix = "calibration"``);
    with the ideal camera the calibrated cube keeps the files' (identity)
    matrices.

    Parameters
    ----------
    rig : RigConfig
        A simulated rig (its seed, lights' spread and ``spectral_camera``).
    out : path
        A folder for the session, the calibration frames and both cubes.
    cameras, lights : list of str, optional
        The session's selection (default: all).
    chart_light : str, optional
    seed : int, optional
        The simulator's seed (default: the rig's).
    exposure_s : float, optional
        One fixed exposure instead of the demo's auto exposure.

    Returns
    -------
    dict
        {"nominal": errors, "calibrated": errors} (:func:`_cube_against_truth`'s
        keys), "colour": whether the chart was used, and "lights": {light:
        {"nominal", "measured", "true"} RGB intensity (the true one as the
        cameras see it, :meth:`~btfkit.rig.sim.dome.SimDome.seen_light_intensity`)}.
    """
    from .cli.radiometric import sim_calibration
    from .processing.build import build_cube
    from .processing.options import ProcessingOptions
    from .rig.session import run_session
    from .rig.sim.dome import SimCamera, SimDome, SimLights
    from .store.dataset import open_dataset

    out = Path(out)
    dome = SimDome(rig, seed=seed)
    cams = list(dome.cameras) if cameras is None else list(cameras)
    ids = list(dome.lights) if lights is None else list(lights)
    plan = demo_plan().model_copy(update={"cameras": cams, "lights": ids})
    if exposure_s is not None:
        plan = plan.model_copy(update={"exposure": ExposureConfig(mode="fixed", brackets_s=[float(exposure_s)])})
    log(f"capturing {len(cams)} cameras × {len(ids)} lights on the simulated dome ...")
    run_session(rig, plan, out / "session", {c: SimCamera(dome, c) for c in cams}, SimLights(dome))
    nominal = sim_calibration(dome, rig)
    chart_light = chart_light or max(ids, key=lambda l: dome.lights[l].position[2] / np.linalg.norm(dome.lights[l].position))
    (out / "white").mkdir(parents=True, exist_ok=True)
    log("calibrating the lights on the white reference and the colour on the chart ...")
    measured = sim_radiometric_calibration(dome, sim_calibration(dome, rig), out / "white", cameras=cams,
                                           lights=sorted(set(ids) | {chart_light}))
    chart = dome.spectral is not None
    if chart:
        measured = sim_colour_calibration(dome, measured, chart_light, out / "white", cameras=cams)
    sc = dome.sensor_cfg
    result: dict = {"colour": chart, "lights": {l: {"nominal": nominal.light(l).intensity, "measured":
                                                    measured.light(l).intensity, "true": dome.seen_light_intensity(l)}
                                                for l in ids}}
    for name, cal, matrix in (("nominal", nominal, "dng"), ("calibrated", measured, "calibration" if chart else "dng")):
        log(f"processing with the {name} calibration ...")
        cube = build_cube(open_dataset(out / "session"), cal, out / f"{name}.zarr",
                          config=ProcessingOptions(colour_matrix=matrix), gain_e_per_dn=sc.gain_e_per_dn,
                          read_noise_dn=sc.read_noise_e / sc.gain_e_per_dn, workers=1)
        result[name] = _cube_against_truth(cube, dome)
    return result
