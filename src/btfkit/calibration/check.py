"""The pre-measurement check: is the reference calibration still right?

Every camera photographs the board on the holder (any placement).  The
calibrations are compared by what they project (mrcal's rule), per camera k:

1. the board's pose in the dome frame is estimated from the *other*
   cameras with the reference calibration (least squares over all their
   corners), so a camera cannot hide its own motion; when no single board
   pose fits all cameras, the one camera whose removal lets the others
   agree is left out of it, so one moved camera does not fail the others
   (with one camera only, the board must lie in the reference placement);
2. corner residual: the board corners projected by the reference camera k
   at that pose, against the corners detected now (RMS, pixels);
3. camera k's pose now: ``cv2.solvePnP`` with its reference intrinsics,
   chained with the board pose; its change against the reference in degrees
   and millimetres, and — what processing feels — the displacement of the
   sample's texel grid between the reference pose and the pose now (RMS and
   maximum, pixels).

A camera passes when every number is within the limits of the rig file's
``[check]`` table (:class:`~btfkit.config.CalibrationCheckConfig`); the
check passes when every camera does and each saw enough corners.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..config import BoardConfig, CalibrationCheckConfig, RigConfig
from ..store.calibration import Calibration
from .board import board_corner_points, board_to_sample_reference
from .detect import BoardDetection
from .extrinsics import pose_difference, texel_grid_points

__all__ = ["CheckThresholds", "CameraCheck", "CheckResult", "check_calibration", "check_rig", "write_check_report"]


#: The check's pass/fail limits: the rig file's ``[check]`` table
#: (``RigConfig.check``), defaults when absent.
CheckThresholds = CalibrationCheckConfig


@dataclass
class CameraCheck:
    id: str
    passed: bool
    n_corners: int
    corner_rms_px: float = float("nan")
    texel_rms_px: float = float("nan")
    texel_max_px: float = float("nan")
    rotation_deg: float = float("nan")
    translation_mm: float = float("nan")
    reasons: list[str] = field(default_factory=list)
    texel_displacement: np.ndarray | None = None  # (n, 2) pixels, over texel_grid_points

    def line(self) -> str:
        verdict = "PASS" if self.passed else "FAIL"
        text = (
            f"{self.id}: {verdict}  texels {self.texel_max_px:.3f} px max ({self.texel_rms_px:.3f} rms), "
            f"corners {self.corner_rms_px:.3f} px rms, rotation {self.rotation_deg:.4f}°, "
            f"translation {self.translation_mm:.3f} mm, {self.n_corners} corners"
        )
        return text + (f"  [{'; '.join(self.reasons)}]" if self.reasons else "")


@dataclass
class CheckResult:
    passed: bool
    cameras: list[CameraCheck]

    def lines(self) -> list[str]:
        return [c.line() for c in self.cameras] + [f"check {'PASSED' if self.passed else 'FAILED'}"]


def _project(cam, R_b, t_b, obj):
    return cam.project(obj @ R_b.T + t_b)


def _board_pose_from(cams, dets, obj_all, init, robust_px=None):
    """Board → dome pose minimising the reprojection error in ``cams``
    (with ``robust_px``: Cauchy loss of that scale, so that a moved camera
    barely pulls)."""
    def res(p):
        R = cv2.Rodrigues(p[:3])[0]
        return np.concatenate([(c.project(d.object_points @ R.T + p[3:]) - d.image_points).ravel() for c, d in zip(cams, dets)])

    x0 = np.concatenate([cv2.Rodrigues(init[0])[0].ravel(), init[1]])
    kw = {"loss": "cauchy", "f_scale": robust_px} if robust_px else {}
    sol = least_squares(res, x0, x_scale="jac", xtol=1e-10, ftol=1e-10, **kw)
    return cv2.Rodrigues(sol.x[:3])[0], sol.x[3:]


def _init_from(reference, cid, det):
    cam = reference.camera(cid).camera
    _ok, r, t = cv2.solvePnP(det.object_points, det.image_points, cam.K, cam.dist)
    Rcb = cv2.Rodrigues(r)[0]
    return cam.R.T @ Rcb, cam.R.T @ (t.ravel() - cam.t)


def _fit_rms(reference, usable, ids, obj_all) -> float:
    """Worst per-camera corner RMS of the board pose fitted to ``ids``."""
    Rb, tb = _board_pose_from([reference.camera(c).camera for c in ids], [usable[c] for c in ids], obj_all,
                              _init_from(reference, ids[0], usable[ids[0]]))
    worst = 0.0
    for c in ids:
        r = _project(reference.camera(c).camera, Rb, tb, usable[c].object_points) - usable[c].image_points
        worst = max(worst, float(np.sqrt(np.mean(np.sum(r**2, axis=1)))))
    return worst


def _consistent_cameras(reference, usable, obj_all, limit_px) -> list[str]:
    """The cameras the board pose is judged by: all of them if one board
    pose fits them all within ``limit_px``; else all but the one whose
    removal makes the rest fit best (one moved camera must not fail the
    others); with fewer than three cameras no camera can be outvoted."""
    ids = list(usable)
    if len(ids) < 3 or _fit_rms(reference, usable, ids, obj_all) <= limit_px:
        return ids
    best = min(ids, key=lambda k: _fit_rms(reference, usable, [c for c in ids if c != k], obj_all))
    rest = [c for c in ids if c != best]
    return rest if _fit_rms(reference, usable, rest, obj_all) <= limit_px else ids


def check_calibration(
    reference: Calibration,
    detections: dict[str, BoardDetection],
    board: BoardConfig,
    thresholds: CalibrationCheckConfig | None = None,
    *,
    placement: str = "reference",
) -> CheckResult:
    """Compare ``reference`` with board detections made now (one per camera).

    Parameters
    ----------
    reference : Calibration
    detections : dict
        Camera → :class:`BoardDetection`.
    board : BoardConfig
    thresholds : CalibrationCheckConfig, optional
        The limits (default: the defaults).
    placement : {"reference", "estimate"}
        "reference": the board lies in its reference placement (the dome
        frame's definition, e.g. in the holder's jig), so every camera is judged
        against the known board pose; "estimate": anywhere on the holder, its
        pose estimated from the other cameras (step 1 above; with narrow
        lenses it needs several cameras around the dome to tell a moved one).

    Returns
    -------
    CheckResult
    """
    th = thresholds or CalibrationCheckConfig()
    obj_all = board_corner_points(board)
    pts = texel_grid_points(reference.grid)
    usable = {c: d for c, d in detections.items() if d is not None and d.ok and d.n >= th.min_corners}
    if placement not in ("reference", "estimate"):
        raise ValueError(f"placement must be 'reference' or 'estimate', got {placement!r}")
    consistent = _consistent_cameras(reference, usable, obj_all, th.max_corner_rms_px) if placement == "estimate" else []
    out = []
    for cc in reference.cameras:
        cid, ref = cc.id, cc.camera
        det = detections.get(cid)
        if cid not in usable:
            n = 0 if det is None else det.n
            out.append(CameraCheck(cid, False, n, reasons=[f"only {n} corners seen (need {th.min_corners})"]))
            continue
        det = usable[cid]
        others = [c for c in consistent if c != cid] if placement == "estimate" else []
        if others:
            init = _init_from(reference, others[0], usable[others[0]])
            Rb, tb = _board_pose_from([reference.camera(c).camera for c in others], [usable[c] for c in others], obj_all, init)
        else:
            Rb, tb = board_to_sample_reference(board)
        corner_res = _project(ref, Rb, tb, det.object_points) - det.image_points
        ok, r, t = cv2.solvePnP(det.object_points, det.image_points, ref.K, ref.dist,
                                rvec=cv2.Rodrigues(ref.R @ Rb)[0], tvec=(ref.R @ tb + ref.t).reshape(3, 1),
                                useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        Rcb = cv2.Rodrigues(r)[0]
        R_now = Rcb @ Rb.T
        t_now = t.ravel() - R_now @ tb
        now = type(ref)(ref.K, ref.dist, R_now, t_now, ref.width, ref.height, name=cid)
        disp = now.project(pts) - ref.project(pts)
        mag = np.linalg.norm(disp, axis=1)
        ang, dc = pose_difference(R_now, t_now, ref.R, ref.t)
        chk = CameraCheck(
            cid, True, det.n, corner_rms_px=float(np.sqrt(np.mean(np.sum(corner_res**2, axis=1)))),
            texel_rms_px=float(np.sqrt(np.mean(mag**2))), texel_max_px=float(mag.max()),
            rotation_deg=ang, translation_mm=1000 * dc, texel_displacement=disp,
        )
        for value, limit, what in (
            (chk.texel_max_px, th.max_texel_displacement_px, "texel displacement"),
            (chk.corner_rms_px, th.max_corner_rms_px, "corner residual"),
            (chk.rotation_deg, th.max_rotation_deg, "rotation"),
            (chk.translation_mm, th.max_translation_mm, "translation"),
        ):
            if limit is not None and not value <= limit:
                chk.reasons.append(f"{what} {value:.3g} > {limit:g}")
        chk.passed = not chk.reasons
        out.append(chk)
    return CheckResult(all(c.passed for c in out) and bool(out), out)


def check_rig(
    rig: RigConfig,
    reference_path,
    *,
    out_dir=None,
    links=None,
    dome=None,
    exposure_s: float = 1.0 / 30.0,
    iso: int = 100,
    light: str | None = None,
) -> CheckResult:
    """The pre-session check of ``rig`` against the calibration file ``reference_path``.

    One frame of the board on the holder in its reference placement per
    camera (:func:`.capture.board_detections`: rendered on the simulated dome
    or for simulated cameras, taken through ``links`` on a real rig), judged
    by :func:`check_calibration` with the rig's ``[check]`` limits.

    Parameters
    ----------
    rig : RigConfig
    reference_path : path
        The calibration file checked against.
    out_dir : path, optional
        Where the HTML report (and the raw frames of real cameras) go.
    links : optional
        The opened devices of a real rig.
    dome : SimDome, optional
        The simulated dome to render on.
    exposure_s : float
    iso : int
    light : str, optional
        The light that is on for the frames.

    Returns
    -------
    CheckResult
    """
    from ..store.calibration import read_calibration
    from .capture import board_detections

    reference = read_calibration(reference_path)
    dets = board_detections(rig, reference, links=links, dome=dome, out_dir=out_dir, exposure_s=exposure_s, iso=iso, light=light)
    result = check_calibration(reference, dets, rig.board, rig.check)
    if out_dir is not None:
        write_check_report(result, reference, out_dir, reference_name=str(reference_path), reference_path=reference_path,
                           limits=rig.check)
    return result


def _png_data_uri(fig) -> str:
    """A matplotlib figure as a ``data:`` URI (the report is one file)."""
    import base64
    import io

    buf = io.BytesIO()
    fig.savefig(buf, dpi=100, format="png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def reference_facts(path) -> dict:
    """What names a reference calibration file: its path, date (its own
    ``created``, and the file's modification time) and sha256."""
    import datetime as _dt
    import hashlib
    import json

    path = Path(path)
    data = path.read_bytes()
    try:
        created = json.loads(data).get("created")
    except (ValueError, AttributeError):
        created = None
    return {"path": str(path.resolve()), "created": created,
            "modified": _dt.datetime.fromtimestamp(path.stat().st_mtime, _dt.timezone.utc).isoformat(timespec="seconds"),
            "sha256": hashlib.sha256(data).hexdigest()}


def _drift_figure(result: CheckResult) -> str:
    """Texel displacement and camera translation per camera, as a PNG data URI."""
    from matplotlib.figure import Figure

    ids = [c.id for c in result.cameras]
    fig = Figure(figsize=(7, 3))
    ax = fig.add_subplot(121)
    ax.bar(ids, [c.texel_max_px for c in result.cameras], color=["tab:green" if c.passed else "tab:red" for c in result.cameras])
    ax.set_ylabel("texel displacement, max (px)")
    ax2 = fig.add_subplot(122)
    ax2.bar(ids, [c.translation_mm for c in result.cameras])
    ax2.set_ylabel("camera translation (mm)")
    fig.tight_layout()
    return _png_data_uri(fig)


def _displacement_image(c, pts) -> str:
    """One camera's texel displacement map as an ``<img>`` element."""
    import html

    from matplotlib.figure import Figure

    f = Figure(figsize=(4, 3.4))
    a = f.add_subplot(111)
    mag = np.linalg.norm(c.texel_displacement, axis=1)
    sc = a.scatter(pts[:, 0] * 1000, pts[:, 1] * 1000, c=mag, cmap="viridis")
    a.quiver(pts[:, 0] * 1000, pts[:, 1] * 1000, c.texel_displacement[:, 0], -c.texel_displacement[:, 1], angles="xy")
    a.set_xlabel("sample x (mm)")
    a.set_ylabel("sample y (mm)")
    a.set_title(f"{c.id}: texel displacement (px)")
    f.colorbar(sc, ax=a)
    f.tight_layout()
    return f'<img src="{_png_data_uri(f)}" alt="texel displacement of {html.escape(c.id)}">'


def _reference_rows(reference: Calibration, reference_name, reference_path) -> str:
    """The reference calibration's table rows (path, date and sha256 when ``reference_path`` is given)."""
    from html import escape as esc

    if reference_path is not None:
        ref = reference_facts(reference_path)
        ref_html = (f"<tr><th>path</th><td>{esc(ref['path'])}</td></tr>"
                    f"<tr><th>created</th><td>{esc(str(ref['created'] or 'not recorded'))}</td></tr>"
                    f"<tr><th>file modified</th><td>{esc(ref['modified'])}</td></tr>"
                    f"<tr><th>sha256</th><td><code>{esc(ref['sha256'])}</code></td></tr>")
    else:
        ref_html = ""
    return (f"<tr><th>reference</th><td>{esc(reference_name or reference.source or 'calibration')}</td></tr>"
            f"<tr><th>source</th><td>{esc(reference.source or '-')}</td></tr>" + ref_html)


def _limit_rows(limits: CalibrationCheckConfig | None) -> str:
    """The limits judged against, as table rows."""
    def lim(v, unit):
        return f"{v:g} {unit}" if v is not None else "reported, not judged"

    th = limits or CalibrationCheckConfig()
    return "".join(f"<tr><th>{what}</th><td>{value}</td></tr>" for what, value in (
        ("texel displacement, max", lim(th.max_texel_displacement_px, "px")),
        ("board corner residual, RMS", lim(th.max_corner_rms_px, "px")),
        ("camera rotation", lim(th.max_rotation_deg, "°")),
        ("camera translation", lim(th.max_translation_mm, "mm")),
        ("corners seen, at least", str(th.min_corners)),
    ))


def write_check_report(result: CheckResult, reference: Calibration, folder, *, reference_name: str | None = None,
                       reference_path=None, limits: CalibrationCheckConfig | None = None) -> Path:
    """A self-contained HTML report, its figures embedded as ``data:`` URIs:
    the verdict, the reference, the limits judged against, a row per
    camera, the drift of every camera and a texel displacement map per
    camera.

    Parameters
    ----------
    result : CheckResult
        The check's result (:func:`check_calibration`).
    reference : Calibration
        The calibration checked against.
    folder : path
        Where ``index.html`` is written (made if missing).
    reference_name : str, optional
        How the reference is named in the report (default: its source).
    reference_path : path, optional
        The reference's file: its path, date and sha256 are shown.
    limits : CalibrationCheckConfig, optional
        The rig's ``[check]`` limits (default: the defaults).

    Returns
    -------
    Path
        ``folder/index.html``.
    """
    import datetime as _dt
    import html

    import matplotlib

    matplotlib.use("Agg", force=False)

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pts = texel_grid_points(reference.grid)
    drift = _drift_figure(result)
    rows, imgs = [], []
    for c in result.cameras:
        if c.texel_displacement is not None:
            imgs.append(_displacement_image(c, pts))
        rows.append(f"<tr><td>{html.escape(c.id)}</td><td>{'PASS' if c.passed else 'FAIL'}</td><td>{c.texel_max_px:.3f}</td>"
                    f"<td>{c.corner_rms_px:.3f}</td><td>{c.rotation_deg:.4f}</td><td>{c.translation_mm:.3f}</td>"
                    f"<td>{c.n_corners}</td><td>{html.escape('; '.join(c.reasons))}</td></tr>")
    esc = html.escape
    ref_html = _reference_rows(reference, reference_name, reference_path)
    limits_html = _limit_rows(limits)
    when = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Calibration check</title></head><body>
<h1>Calibration check: {'PASSED' if result.passed else 'FAILED'}</h1>
<p>Checked {esc(when)}.</p>
<h2>Reference calibration</h2><table border="1" cellpadding="4">{ref_html}</table>
<h2>Limits</h2><table border="1" cellpadding="4">{limits_html}</table>
<h2>Cameras</h2>
<table border="1" cellpadding="4"><tr><th>camera</th><th>result</th><th>texel max (px)</th><th>corner RMS (px)</th>
<th>rotation (°)</th><th>translation (mm)</th><th>corners</th><th>why</th></tr>
{''.join(rows)}</table>
<h2>Drift per camera</h2><img src="{drift}" alt="drift per camera">
<h2>Displacement of the texel grid</h2>{''.join(imgs)}
</body></html>"""
    path = folder / "index.html"
    from ..store.atomic import atomic_write_bytes

    atomic_write_bytes(path, page.encode("utf-8"))
    return path
