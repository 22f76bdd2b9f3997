"""The renders and the HTML report of ``btfkit run`` (see :mod:`btfkit.run`).

Images for people are tone mapped as the viewer's previews are, never
clipped (:func:`tone_map`, :mod:`btfkit.viewer.tonemap`): the lit pixels'
log-average luminance at the photographic key, the filmic curve with a
logarithmic shoulder that brings the brightest pixel (of the image, or of
the set shown together) just below white, so a glossy highlight thousands
of times brighter than the diffuse surround keeps its shape.  Measured and
fitted images of a pair share one mapping.

The report is one HTML file: every image is a ``data:`` URI (PNG, base64),
the calibration check's report is embedded (``iframe srcdoc``) with its
own images inlined, and nothing is linked.
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
from pathlib import Path

import numpy as np

from .store.atomic import atomic_write_text

__all__ = ["tone_map", "png_bytes", "choose_pairs", "render_stage", "write_report"]

_MAGENTA = np.array([200, 0, 200], np.uint8)
#: above this fraction of saturated samples the report marks the count (as ``btfkit process`` warns)
SATURATED_WARN_FRACTION = 0.001


# --- images ------------------------------------------------------------------------------


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb @ np.array([0.2126, 0.7152, 0.0722])


def tone_exposure(images, valid=None) -> tuple[float, float]:
    """(exposure, white) for a set of linear images shown together, as the
    viewer's previews take them (:mod:`btfkit.viewer.tonemap`): the
    exposure mapping the lit pixels' log-average luminance to the key,
    and the brightest exposed channel, which the tone curve keeps below
    white."""
    from .viewer.tonemap import auto_exposure, brightest

    rgb = np.concatenate([np.maximum(np.asarray(im, np.float64), 0).reshape(-1, 3) for im in images])
    if valid is not None:
        rgb = rgb[np.concatenate([np.asarray(v).ravel() for v in valid])]
    exposure = auto_exposure(rgb)
    return exposure, exposure * brightest(rgb)


def tone_map(linear, exposure: float, white: float | None) -> np.ndarray:
    """Linear RGB (H, W, 3) → display uint8, never clipped: the viewer's
    preview transform (:func:`btfkit.viewer.tonemap.display_encode` of the
    exposed values, its shoulder keeping ``white`` below code 255),
    so the report's images are ``btfkit render``'s.  ``white`` None:
    linear, sRGB encoded (an exposure that puts the brightest pixel at 1),
    a saturated colour divided by its largest channel."""
    from .viewer.tonemap import display_encode

    rgb = np.maximum(np.nan_to_num(np.asarray(linear, np.float64), nan=0.0, posinf=0.0), 0.0) * exposure
    if white is None:
        encoded = display_encode(rgb / np.maximum(rgb.max(axis=-1, keepdims=True), 1.0), "none")
    else:
        encoded = display_encode(rgb, "filmic", white)
    return np.rint(np.clip(encoded, 0.0, 1.0) * 255.0).astype(np.uint8)


def png_bytes(rgb8: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb8[..., ::-1]))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 RGB image
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _write_png(path: Path, rgb8: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png_bytes(rgb8))


def _figure_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


# --- the render stage ----------------------------------------------------------------------


def _deg(v) -> tuple[float, float]:
    from .geometry import vector_to_spherical

    th, ph = vector_to_spherical(np.asarray(v, np.float64))
    return round(float(np.rad2deg(th)), 1), round(float(np.rad2deg(ph)) % 360.0, 1)


def choose_pairs(view_dirs: np.ndarray, light_dirs: np.ndarray, n: int, held=None) -> list[tuple[int, int]]:
    """``n`` (view, light) pairs from the most specular (view nearest the
    light's mirror direction) to the least, evenly spread over the pairs
    sorted by that angle; pairs seen or lit within 10° of the horizon are
    left out (their texels are mostly masked).  ``held`` (V, L) bool: the
    pairs a fit held out; the most specular of them replaces the last pick
    when none was picked (a held-out pair shows how the fit interpolates)."""
    if n <= 0:
        return []
    mirror = light_dirs * np.array([-1.0, -1.0, 1.0])
    cosang = np.clip(view_dirs @ mirror.T, -1, 1)  # (V, L)
    ok = (view_dirs[:, 2] > np.sin(np.deg2rad(10)))[:, None] & (light_dirs[:, 2] > np.sin(np.deg2rad(10)))[None]
    cand = [(float(-cosang[v, l]), v, l) for v, l in zip(*np.nonzero(ok))]
    if not cand:
        cand = [(float(-cosang[v, l]), v, l) for v in range(len(view_dirs)) for l in range(len(light_dirs))]
    cand.sort()
    picks = np.unique(np.round(np.linspace(0, len(cand) - 1, min(n, len(cand)))).astype(int))
    out = [(int(cand[i][1]), int(cand[i][2])) for i in picks]
    if held is not None and np.any(held) and not any(held[v, l] for v, l in out):
        first = next(((int(v), int(l)) for _, v, l in cand if held[v, l]), None)
        if first is not None:
            out[-1] = first
    return out


def _pair_images(cube, fit_path: Path, pairs):
    """Measured and fitted (R, C, 3) images and the mask of each pair: one
    pass over the cube's tiles; the fit's lobes at every texel's own
    directions, its basis (if any) from its table as the viewer draws it."""
    from .fitting.evaluate import Evaluator
    from .geometry import mean_directions
    from .reflectance import btf_value
    from .store.fit import read_fit

    fit = read_fit(fit_path)
    R, C, CH = cube.rows, cube.cols, cube.data.shape[-1]
    n = len(pairs)
    meas = np.zeros((n, R, C, CH), np.float32)
    mask = np.zeros((n, R, C), np.uint8)
    wi = np.zeros((n, R, C, 3))
    wr = np.zeros((n, R, C, 3))
    vs = np.array([v for v, _ in pairs])
    ls = np.array([l for _, l in pairs])
    for r0, r1, c0, c1 in cube.tiles():
        values, m, twi, twr = cube.read_tile(r0, r1, c0, c1)
        meas[:, r0:r1, c0:c1] = values[vs, ls]
        mask[:, r0:r1, c0:c1] = m[vs, ls]
        wi[:, r0:r1, c0:c1] = twi[ls]
        wr[:, r0:r1, c0:c1] = twr[vs]
    has_basis = fit.basis is not None or fit.residual_rank > 0
    mv, ml = mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
    fitted = []
    for i, (v, l) in enumerate(pairs):
        lobes = btf_value(fit.params, wi[i], wr[i], cos_included=fit.cos_included)
        if not has_basis:
            fitted.append(lobes)
            continue
        whole = Evaluator(fit, mv[[v]], ml[[l]], cube=cube)()[0, 0]
        if fit.model == "guided":  # at a table pair the value is the table entry itself
            fitted.append(whole)
        else:  # the lobes at each texel's own directions, not at the sample's mean ones
            at_mean = btf_value(fit.params, ml[l][None, None], mv[v][None, None], cos_included=fit.cos_included)
            fitted.append(whole - at_mean + lobes)
    return meas, np.asarray(fitted, np.float64), mask, mv, ml


def _pair_figure(meas, fitted, mask, title) -> tuple[bytes, float]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    valid = mask == 0
    exposure, white = tone_exposure([meas, fitted], [valid, valid])
    left = tone_map(meas, exposure, white)
    left[~valid] = _MAGENTA
    right = tone_map(fitted, exposure, white)
    d = np.where(valid[..., None], fitted - meas, 0.0)
    ref = np.sqrt(np.sum(np.where(valid[..., None], meas, 0.0) ** 2))
    rel = float(np.sqrt(np.sum(d**2)) / ref) if ref > 0 else float("nan")
    mean_lum = float(np.mean(_luminance(np.maximum(meas, 0))[valid])) if valid.any() else 1.0
    diff = np.where(valid, np.abs(_luminance(d)) / max(mean_lum, 1e-30), np.nan)
    # the same pair exposed for its brightest texel (linear, that texel at white): the highlight's shape
    peak = max(float(np.max(_luminance(np.maximum(meas, 0))[valid], initial=0.0)),
               float(np.max(_luminance(np.maximum(fitted, 0))[valid], initial=0.0)), 1e-30)
    hi_l = tone_map(meas, 1.0 / peak, None)
    hi_l[~valid] = _MAGENTA
    hi_r = tone_map(fitted, 1.0 / peak, None)
    fig = Figure(figsize=(10.5, 6.6))
    axes = fig.subplots(2, 3)
    for ax, img, t in ((axes[0, 0], left, "measured (magenta: masked)"), (axes[0, 1], right, "fitted"),
                       (axes[1, 0], hi_l, "measured, exposed for its peak"), (axes[1, 1], hi_r, "fitted, same")):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(t, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    im = axes[0, 2].imshow(diff, cmap="magma", interpolation="nearest", vmin=0)
    axes[0, 2].set_title("|fitted − measured| luminance / mean", fontsize=9)
    axes[0, 2].set_xticks([])
    axes[0, 2].set_yticks([])
    fig.colorbar(im, ax=axes[0, 2], fraction=0.046)
    ml_, fl_ = _luminance(np.maximum(meas, 0))[valid], _luminance(np.maximum(fitted, 0))[valid]
    ax = axes[1, 2]
    pos = (ml_ > 0) & (fl_ > 0)
    if pos.any():
        ax.loglog(ml_[pos], fl_[pos], ".", ms=2, alpha=0.5)
        lo, hi = float(min(ml_[pos].min(), fl_[pos].min())), float(max(ml_[pos].max(), fl_[pos].max()))
        ax.loglog([lo, hi], [lo, hi], "k-", lw=0.6)
    from matplotlib.ticker import NullFormatter

    for axis in (ax.xaxis, ax.yaxis):  # decades only: minor labels of a short log axis overlap
        axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("measured luminance", fontsize=8)
    ax.set_ylabel("fitted", fontsize=8)
    ax.set_title("per texel", fontsize=9)
    ax.tick_params(labelsize=7)
    fig.suptitle(f"{title}; relative RMSE {rel:.4f}", fontsize=10)
    fig.tight_layout()
    return _figure_png(fig), rel


class _Counter:
    """``say("render", done, total)`` after each image."""

    def __init__(self, total: int, say):
        self.done, self.total, self.say = 0, total, say

    def step(self) -> None:
        self.done += 1
        self.say("render", self.done, self.total)


def _render_preview(ctx, material, out: Path, rcfg, size) -> dict:
    """The plane under the preview's view and light, tone-mapped to ``preview.png``."""
    from .viewer.mesh import mesh_by_name
    from .viewer.scene import Light, MeshRenderer, orbit_camera

    plane = mesh_by_name("plane", material.tile_size_m)
    vt, vp = np.deg2rad(rcfg.preview_view_deg)
    light = Light.distant(*np.deg2rad(rcfg.preview_light_deg))
    camera = orbit_camera(plane.radius, view_theta=vt, view_phi=vp, size=size)
    with MeshRenderer(ctx, material, plane, size) as r:
        img = r.render(camera, [light])
    exposure, white = tone_exposure([img])
    _write_png(out / "preview.png", tone_map(img, exposure, white))
    return {"file": "preview.png", "view_deg": list(rcfg.preview_view_deg), "light_deg": list(rcfg.preview_light_deg)}


def _render_turntable(ctx, material, out: Path, rcfg, size, counter: _Counter) -> dict:
    """The turntable's frames, one exposure for the whole turn, as ``turntable/frame_NNNN.png``."""
    from .viewer.mesh import mesh_by_name
    from .viewer.scene import Light, MeshRenderer, orbit_camera, turntable

    frames = []
    mesh = mesh_by_name(rcfg.turntable_mesh, material.tile_size_m)
    vt, vp = np.deg2rad(rcfg.turntable_view_deg)
    light = Light.distant(*np.deg2rad(rcfg.turntable_light_deg))
    camera = orbit_camera(mesh.radius, view_theta=vt, view_phi=vp, size=size)
    with MeshRenderer(ctx, material, mesh, size) as r:
        for i in range(rcfg.turntable_frames):
            frames.append(r.render(camera, [light], model=turntable(2 * np.pi * i / rcfg.turntable_frames)))
            counter.step()
    exposure, white = tone_exposure(frames)  # one exposure for the whole turn
    names = []
    for i, f in enumerate(frames):
        names.append(f"turntable/frame_{i:04d}.png")
        _write_png(out / names[-1], tone_map(f, exposure, white))
    return {"files": names, "mesh": rcfg.turntable_mesh, "view_deg": list(rcfg.turntable_view_deg),
            "light_deg": list(rcfg.turntable_light_deg)}


def _render_pairs(cube_path: Path, fit_path: Path, out: Path, n_pairs: int, counter: _Counter) -> list:
    """Measured vs fitted images of ``n_pairs`` (view, light) pairs (held-out ones marked), as PNG figures."""
    from .geometry import mean_directions
    from .store.cube import open_cube
    from .store.fit import read_fit

    cube = open_cube(cube_path)
    mv0, ml0 = mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
    fs = read_fit(fit_path).attrs.get("summary") or {}
    held = np.zeros((cube.n_views, cube.n_lights), bool)
    held[list(fs.get("holdout_views") or []), :] = True
    held[:, list(fs.get("holdout_lights") or [])] = True
    pairs = choose_pairs(mv0, ml0, n_pairs, held)
    meas, fitted, mask, mv, ml = _pair_images(cube, fit_path, pairs)
    vids = cube.attrs.get("view_ids") or [str(i) for i in range(cube.n_views)]
    lids = cube.attrs.get("light_ids") or [str(i) for i in range(cube.n_lights)]
    pairs_info = []
    for i, (v, l) in enumerate(pairs):
        vdeg, ldeg = _deg(mv[v]), _deg(ml[l])
        title = (f"view {vids[v]} (θ {vdeg[0]:.0f}°, φ {vdeg[1]:.0f}°), light {lids[l]} "
                 f"(θ {ldeg[0]:.0f}°, φ {ldeg[1]:.0f}°)" + (", held out of the fit" if held[v, l] else ""))
        png, rel = _pair_figure(meas[i], fitted[i], mask[i], title)
        name = f"pairs/pair_{i:02d}_v{v}_l{l}.png"
        (out / "pairs").mkdir(exist_ok=True)
        (out / name).write_bytes(png)
        pairs_info.append({"file": name, "view": vids[v], "light": lids[l], "view_deg": list(vdeg),
                           "light_deg": list(ldeg), "rel_rmse": None if rel != rel else rel,
                           "valid_fraction": float(np.mean(mask[i] == 0)), "held_out": bool(held[v, l])})
        counter.step()
    return pairs_info


def render_stage(cube_path: Path, fit_path: Path, out: Path, rcfg, say) -> dict:
    """Write the preview, the turntable frames and the measured-vs-fitted pairs into ``out`` (PNG).

    Parameters
    ----------
    cube_path, fit_path : Path
        The run's cube and fit.
    out : Path
        An existing folder the images and ``renders.json`` go to.
    rcfg : RenderConfig
        The run's ``[render]`` options.
    say : callable
        ``say("render", done, total)`` after each image.

    Returns
    -------
    dict
        What was written (relative names), as ``renders.json`` holds it.
    """
    from .viewer.gl import create_context
    from .viewer.material import load_material

    size = (rcfg.size, rcfg.size)
    material = load_material(fit_path)
    info = {"model": material.model, "material": material.describe(), "size": list(size)}
    ctx = create_context()
    counter = _Counter(1 + rcfg.turntable_frames + rcfg.pairs, say)
    try:
        info["preview"] = _render_preview(ctx, material, out, rcfg, size)
        counter.step()
        if rcfg.turntable_frames:
            info["turntable"] = _render_turntable(ctx, material, out, rcfg, size, counter)
    finally:
        ctx.release()
    info["pairs"] = _render_pairs(cube_path, fit_path, out, rcfg.pairs, counter) if rcfg.pairs else []
    (out / "renders.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


# --- the report ----------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:24px auto;max-width:1120px;
color:#1d1d1f;line-height:1.4;padding:0 16px}
h1{font-size:1.6em;margin-bottom:0.2em}h2{margin-top:1.6em;border-bottom:1px solid #ccc;padding-bottom:4px}
table{border-collapse:collapse;margin:8px 0 12px 0;font-size:0.92em}
th,td{border:1px solid #c8c8c8;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f0f0f2}td.n{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;height:auto}figure{margin:10px 0}figcaption{font-size:0.88em;color:#555}
.grid{display:flex;flex-wrap:wrap;gap:6px}.grid figure{margin:0}.grid img{width:180px}
.ok{color:#186b1e;font-weight:600}.bad{color:#b00020;font-weight:600}.muted{color:#666}
iframe{width:100%;height:960px;border:1px solid #ccc}code{font-size:0.9em}
nav a{margin-right:12px}
"""


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _img(png: bytes, alt: str, caption: str | None = None, width: int | None = None) -> str:
    w = f' width="{int(width)}"' if width else ""
    img = f'<img src="{data_uri(png)}" alt="{html.escape(alt)}"{w}>'
    return f"<figure>{img}<figcaption>{html.escape(caption)}</figcaption></figure>" if caption else img


def _table(header, rows, numeric=()) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header) if header else ""
    body = []
    for row in rows:
        cells = []
        for i, c in enumerate(row):
            cls = ' class="n"' if i in numeric else ""
            cells.append(f"<td{cls}>{c if isinstance(c, _Raw) else html.escape(str(c))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table>{f'<tr>{head}</tr>' if head else ''}{''.join(body)}</table>"


class _Raw(str):
    """Table cell HTML that is not escaped."""


def _kv(pairs) -> str:
    return _table(None, [(_Raw(f"<b>{html.escape(str(k))}</b>"), v) for k, v in pairs if v is not None and v != ""])


def _fmt(x, digits=4) -> str:
    if isinstance(x, float):
        return f"{x:.{digits}g}" if x == x else "—"
    return str(x)


def _session_section(session: Path, say) -> str:
    from .store.dataset import open_dataset

    ds = open_dataset(session)
    m = ds.manifest
    rig = ds.rig
    frames = ds.frames
    per_pair: dict = {}
    for f in frames:
        per_pair[(f.camera, f.light)] = per_pair.get((f.camera, f.light), 0) + 1
    cams = sorted({f.camera for f in frames})
    lights = sorted({f.light for f in frames})
    exp = [f.exposure_s for f in frames]
    report = {}
    if (session / "report.json").is_file():
        try:
            report = json.loads((session / "report.json").read_text())
        except (OSError, ValueError):
            report = {}
    planned = ds.planned_pairs() if hasattr(ds, "planned_pairs") else []
    rows = [
        ("session", ds.session_id), ("sample", m.get("sample_id")), ("notes", m.get("notes")),
        ("dataset", str(session)), ("rig", rig.get("name")), ("created", m.get("created")),
        ("status", m.get("status")),
        ("cameras", f"{len(cams)}: {', '.join(cams)}"), ("lights", f"{len(lights)}"),
        ("frames", len(frames)),
        ("(camera, light) pairs", f"{len(per_pair)} captured" + (f" of {len(planned)} planned" if planned else "")),
        ("brackets per pair", f"{min(per_pair.values())} … {max(per_pair.values())}" if per_pair else "—"),
        ("exposures", f"{min(exp) * 1e3:.3g} … {max(exp) * 1e3:.3g} ms" if exp else "—"),
    ]
    if report:
        rows += [("capture time", f"{report.get('seconds', 0):.1f} s"),
                 ("failed pairs", len(report.get("failures", []))), ("retried pairs", len(report.get("retried", [])))]
    parts = ["<h2 id=session>Session</h2>", _kv(rows)]
    sheet = session / "contact_sheet.png"
    png = None
    if sheet.is_file():
        png = sheet.read_bytes()
    else:
        import tempfile

        from .rig.session_report import contact_sheet

        with tempfile.TemporaryDirectory() as tmp:
            made = contact_sheet(ds, Path(tmp) / "sheet.png")
            png = made.read_bytes() if made else None
    if png:
        parts.append(_img(png, "contact sheet", "contact sheet: one frame per camera (the longest exposure), "
                                                "camera RGB at half size"))
    if report.get("failures"):
        parts.append(_table(["camera", "light", "reason"], [(f.get("camera"), f.get("light"), f.get("reason"))
                                                            for f in report["failures"]]))
    return "\n".join(parts)


def _inline_check(check: Path) -> str:
    """The check report's HTML with its relative images inlined, as an iframe's srcdoc."""
    page = check.read_text(encoding="utf-8", errors="replace")

    def inline(match):
        src = match.group(2)
        if src.startswith("data:") or "://" in src:
            return match.group(0)
        f = (check.parent / src)
        if f.is_file() and f.suffix.lower() == ".png":
            return f'{match.group(1)}"{data_uri(f.read_bytes())}"'
        return f'{match.group(1)}"" data-missing="{html.escape(src)}"'

    page = re.sub(r'(src=)"([^"]*)"', inline, page)
    verdict = re.search(r"<h1[^>]*>(.*?)</h1>", page, re.S)
    text = re.sub(r"<[^>]+>", "", verdict.group(1)).strip() if verdict else "calibration check"
    cls = "ok" if "PASS" in text.upper() else "bad" if "FAIL" in text.upper() else ""
    return (f'<p class="{cls}">{html.escape(text)}</p>'
            f'<iframe title="calibration check" sandbox srcdoc="{html.escape(page, quote=True)}"></iframe>')


def _calibration_section(calibration: Path, check: Path | None, session: Path) -> str:
    from .store.calibration import read_calibration
    from .store.dataset import sha256_file

    try:
        manifest = json.loads((session / "manifest.json").read_text())
    except (OSError, ValueError):
        manifest = {}
    cal = read_calibration(calibration)
    raw = json.loads(calibration.read_text())
    sha = sha256_file(calibration)
    rows = [("file", str(calibration)), ("sha256", _Raw(f"<code>{sha}</code>")),
            ("source", cal.source), ("created", raw.get("created"))]
    copy = manifest.get("calibration") if isinstance(manifest.get("calibration"), dict) else None
    if copy and Path(calibration).resolve() == (session / str(copy.get("file", ""))).resolve():
        same = copy.get("sha256") == sha
        rows += [("taken by the session", f"{copy.get('installed', '?')} from {copy.get('source_path', '?')}"
                  + (f" ({copy['origin']})" if copy.get("origin") else "")),
                 ("matches the copy taken", _Raw('<span class="ok">yes (sha256)</span>') if same else
                  _Raw('<span class="bad">NO: the file changed since the session took it</span>'))]
    elif copy:
        rows.append(("the session's own", f"{copy.get('file')} (not used: another calibration was given)"))
    rows += [("sample grid", f"{cal.grid.rows} × {cal.grid.cols} texels of {cal.grid.pitch * 1e3:.3g} mm"),
             ("lights", len(cal.lights))]
    cam_rows = []
    for c in cal.cameras:
        K = c.camera.K
        st = c.stats or {}
        cam_rows.append((c.id, c.serial, f"{c.camera.width}×{c.camera.height}", f"{K[0, 0]:.1f}",
                         f"{K[0, 2]:.1f}, {K[1, 2]:.1f}", _fmt(st.get("rms_px", float("nan"))),
                         _fmt(st.get("projection_sigma_max_px", float("nan"))),
                         _fmt(st.get("centre_sigma_mm", float("nan")))))
    parts = ["<h2 id=calibration>Calibration</h2>", _kv(rows),
             _table(["camera", "serial", "image", "f (px)", "principal point (px)", "reprojection RMS (px)",
                     "projection σ max (px)", "centre σ (mm)"], cam_rows, numeric=(3, 5, 6, 7))]
    parts.append("<h3>Calibration check</h3>")
    if check is not None:
        parts.append(f"<p class=muted>the pre-session check's report in the dataset: {html.escape(str(check))}</p>")
        facts = check.parent / "check.json"
        if facts.is_file():
            try:
                c = json.loads(facts.read_text())
            except (OSError, ValueError):
                c = {}
            ref = c.get("reference") or {}
            verdict = {True: _Raw('<span class="ok">passed</span>'), False: _Raw('<span class="bad">FAILED</span>')}
            parts.append(_kv([("check", verdict.get(c.get("passed"), "—")), ("reference", ref.get("path")),
                              ("reference created", ref.get("created")),
                              ("reference sha256", _Raw(f"<code>{html.escape(str(ref.get('sha256', '')))}</code>"))]))
        parts.append(_inline_check(check))
    else:
        parts.append("<p class=muted>no calibration check report in the dataset (the session was not checked "
                     "against a reference calibration before it started)</p>")
    return "\n".join(parts)


def _mask_section(cube, processed, session: Path) -> str:
    from .store.cube import MASK_REASONS

    s = processed["mask_statistics"]
    V, L, R, C, CH = cube.shape
    rows = [("valid", f"{s['valid']:,}", f"{100 * s['valid_fraction']:.3f} %")]
    meaning = {"saturated": "at the white level in every bracket", "shadowed": "light below the horizon",
               "unseen": "outside the image or too grazing", "invalid": "not finite",
               "unsampled": "outside the measured directions (resampling)", "dark": "at the ADC floor in every bracket",
               "unresolved": "a colour not resolved inside the texel, beside a step"}
    for name in MASK_REASONS.values():
        r = s["reasons"].get(name, {"count": 0, "fraction": 0.0})
        frac = f"{100 * r['fraction']:.3f} %"
        if name == "saturated" and r["fraction"] > SATURATED_WARN_FRACTION:  # highlights the fit cannot see
            frac = _Raw(f'<span class="bad">{frac}</span>')
        rows.append((f"{name} ({meaning.get(name, '')})", f"{r['count']:,}", frac))
    parts = ["<h2 id=cube>Cube and mask statistics</h2>",
             _kv([("cube", str(cube.path)), ("shape", f"{V} views × {L} lights × {R}×{C} texels × {CH} channels"),
                  ("working space", cube.attrs.get("working_space")),
                  ("cos θ_i included", cube.attrs.get("cos_included"))]),
             f"<p>{s['samples']:,} samples (view, light, texel); a sample masked for several reasons counts under "
             f"each.</p>",
             _table(["", "samples", "fraction"], rows, numeric=(1, 2))]
    try:
        saturated = json.loads((session / "manifest.json").read_text()).get("saturated_pairs") or []
    except (OSError, ValueError):
        saturated = []
    if saturated:
        top = sorted(saturated, key=lambda r: -float(r.get("fraction", 0)))[:12]
        parts.append(f"<p>{len(saturated)} (camera, light) pair(s) stayed saturated after the capture's last "
                     "bracket (the session's record; the most saturated first):</p>"
                     + _table(["camera", "light", "saturated fraction of the sample region", "shortest exposure",
                               "why no further bracket"],
                              [(r.get("camera"), r.get("light"), f"{100 * float(r.get('fraction', 0)):.2f} %",
                                f"{1e3 * float(r.get('shortest_s', 0)):.3g} ms", r.get("stop", "")) for r in top],
                              numeric=(2, 3)))
    if processed.get("n_warnings"):
        parts.append(f"<p>{processed['n_warnings']} processing warning(s):</p><ul>"
                     + "".join(f"<li>{html.escape(w)}</li>" for w in processed["warnings"][:12]) + "</ul>")
    return "\n".join(parts)


def _fit_maps_png(fit) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    p = fit.params
    panels = []
    rho_d = np.asarray(p.rho_d, np.float64)
    if np.any(rho_d):
        panels.append(("ρ_d (RGB, scaled to its max)", np.clip(rho_d / max(float(rho_d.max()), 1e-30), 0, 1), None))
    if p.n_lobes and np.any(p.rho_s):
        panels.append(("ρ_s (mean of RGB)", np.mean(np.asarray(p.rho_s, np.float64), axis=-1), "viridis"))
        n = np.asarray(p.lobe_n, np.float64)[..., 0]
        panels.append(("lobe exponent n (first lobe, log₁₀)", np.log10(np.maximum(n, 1e-3)), "cividis"))
    panels.append(("relative RMSE per texel", np.asarray(fit.rel_rmse, np.float64), "magma"))
    fig = Figure(figsize=(3.4 * len(panels), 3.2))
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    for ax, (title, img, cmap) in zip(axes, panels):
        im = ax.imshow(img, cmap=cmap, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        if cmap is not None:
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    return _figure_png(fig)


def _candidates_table(cands: list) -> str:
    """The chosen representation and, per family, its best candidate at most
    as large (what the choice weighed it against); the fit's report.md lists all."""
    chosen = next((c for c in cands if c.get("chosen")), None)
    limit = chosen.get("floats_per_texel", np.inf) if chosen else np.inf

    def score(c):
        v = c.get("rel_all")
        return v if isinstance(v, (int, float)) and v == v else np.inf

    best: dict = {}
    for c in cands:
        if c.get("floats_per_texel", np.inf) <= limit + 1e-9:
            key = (c.get("family"), c.get("colour"), c.get("guide"))
            if key not in best or score(c) < score(best[key]):
                best[key] = c
    rows = sorted(best.values(), key=lambda c: (not c.get("chosen"), c.get("floats_per_texel", 0)))
    if chosen is not None and chosen not in rows:
        rows.insert(0, chosen)
    body = [(_Raw(f"<b>{html.escape(str(c.get('label', c.get('family'))))}</b>") if c.get("chosen")
             else c.get("label", c.get("family")), _fmt(c.get("floats_per_texel", float("nan"))),
             _fmt(c.get("rel_fit", float("nan"))), _fmt(c.get("rel_hold", float("nan"))),
             _fmt(c.get("rel_all", float("nan"))), "chosen" if c.get("chosen") else "") for c in rows]
    return (f"<p>{len(cands)} candidates tried (every one in the fit's report.md); the chosen one and each "
            "family's best at most as large, by the error over every measured pair:</p>"
            + _table(["representation", "floats per texel", "relative RMSE, fitted", "held out", "all pairs", ""],
                     body, numeric=(1, 2, 3, 4)))


def _fit_section(fit_path: Path, fitted: dict) -> str:
    from .store.fit import read_fit

    fit = read_fit(fit_path)
    s = fitted.get("summary", {})
    opts = fit.attrs.get("options") or {}
    rows = [("fit folder", str(fit_path)), ("model", fit.model), ("representation asked", fitted.get("representation")),
            ("mode", fit.attrs.get("mode")), ("solver", fit.attrs.get("solver")),
            ("criterion", fit.attrs.get("criterion"))]
    scalar = [(k.replace("_", " "), _fmt(v)) for k, v in s.items() if isinstance(v, (int, float, str)) and
              not isinstance(v, bool)]
    parts = ["<h2 id=fit>Fit</h2>", _kv(rows + scalar)]
    if s.get("chosen_models"):
        parts.append("<p>chosen lobe models per texel (number of lobes; i isotropic, a anisotropic):</p>"
                     + _table(["model", "texels"], list(s["chosen_models"].items()), numeric=(1,)))
    if s.get("status"):
        parts.append(_table(["fit status", "texels"], list(s["status"].items()), numeric=(1,)))
    cands = (fit.attrs.get("summary") or {}).get("candidates")
    if isinstance(cands, list) and cands and isinstance(cands[0], dict):
        parts.append(_candidates_table(cands))
    parts.append(_img(_fit_maps_png(fit), "fit maps", "parameter maps and the fit's error per texel"))
    for name, caption in (("candidates.png", "size and error of every candidate"),
                          ("chosen_models.png", "chosen models"), ("residual.png", "residual singular values")):
        f = fit_path / name
        if f.is_file():
            parts.append(_img(f.read_bytes(), name, caption))
    if opts:
        parts.append("<details><summary>fit options</summary><pre>" + html.escape(json.dumps(opts, indent=1))
                     + "</pre></details>")
    return "\n".join(parts)


def _renders_section(renders: Path, rendered: dict) -> str:
    parts = ["<h2 id=pairs>Measured and fitted</h2>",
             "<p>The cube's measured values and the fit at the same (view, light) pairs, texel for texel, from "
             "the most specular pair to the least; both images of a pair share one exposure.</p>"]
    for p in rendered.get("pairs", []):
        rel = p.get("rel_rmse")
        parts.append(_img((renders / p["file"]).read_bytes(), f"pair {p['view']} {p['light']}",
                          f"view {p['view']}, light {p['light']}{' (held out of the fit)' if p.get('held_out') else ''}: "
                          "relative RMSE "
                          f"{_fmt(rel) if rel is not None else '—'}, valid texels {100 * p['valid_fraction']:.1f} %"))
    parts.append("<h2 id=renders>Renders</h2>")
    pv = rendered.get("preview")
    if pv:
        parts.append(_img((renders / pv["file"]).read_bytes(), "preview",
                          f"{rendered.get('material')}: the sample seen from θ {pv['view_deg'][0]:g}°, "
                          f"φ {pv['view_deg'][1]:g}°, lit from θ {pv['light_deg'][0]:g}°, φ {pv['light_deg'][1]:g}°",
                          width=min(int(rendered["size"][0]), 512)))
    tt = rendered.get("turntable")
    if tt:
        n = len(tt["files"])
        parts.append(f"<p>turntable: the material on a {html.escape(tt['mesh'])}, turned once about the normal in "
                     f"{n} frames; seen from θ {tt['view_deg'][0]:g}°, lit from θ {tt['light_deg'][0]:g}°, "
                     f"φ {tt['light_deg'][1]:g}°</p><div class=grid>")
        for i, f in enumerate(tt["files"]):
            parts.append(f"<figure>{_img((renders / f).read_bytes(), f'frame {i}')}"
                         f"<figcaption>{360 * i / n:.0f}°</figcaption></figure>")
        parts.append("</div>")
    return "\n".join(parts)


def _stages_section(records: dict) -> str:
    rows = []
    for name, rec in records.get("stages", {}).items():
        status = "this report" if name == "report" and rec.get("status") == "started" else rec.get("status")
        rows.append((name, status, f"{rec.get('seconds', 0):.1f}" if rec.get("seconds") is not None else "",
                     rec.get("finished", ""), _Raw(f"<code>{rec.get('key', '')[:16]}</code>")))
    return ("<h2 id=stages>Stages</h2><p>Each stage is redone only when its inputs (their hashes below) or "
            "its output changed.</p>" + _table(["stage", "status", "seconds", "finished", "inputs key"], rows,
                                              numeric=(2,)))


def write_report(path: Path, *, session, calibration, check, cube, fit, renders, processed, fitted, rendered,
                 records, say) -> Path:
    """The report: one HTML file, every image embedded."""
    from .store.cube import open_cube

    c = open_cube(cube)
    sections = [("session", lambda: _session_section(Path(session), say)),
                ("calibration", lambda: _calibration_section(Path(calibration), check, Path(session))),
                ("cube", lambda: _mask_section(c, processed, Path(session))),
                ("fit", lambda: _fit_section(Path(fit), fitted)),
                ("renders", lambda: _renders_section(Path(renders), rendered))]
    body = []
    for i, (_name, make) in enumerate(sections):
        body.append(make())
        say("report (sections)", i + 1, len(sections))
    body.append(_stages_section(records))
    s = processed["mask_statistics"]
    fs = fitted.get("summary", {})
    err = fs.get("median_rel_rmse", fs.get("rel_rmse"))
    V, L, R, C, _ = c.shape
    title = f"btfkit run: {Path(session).name}"
    head = (f"<h1>{html.escape(title)}</h1><p>{V} views × {L} lights × {R}×{C} texels, "
            f"{100 * s['valid_fraction']:.2f} % of the samples valid; fitted with <b>{html.escape(str(fitted['model']))}"
            f"</b>" + (f", relative RMSE {err:.4f}" if isinstance(err, float) else "") + ".</p>"
            "<nav><a href=#session>session</a><a href=#calibration>calibration</a><a href=#cube>mask statistics</a>"
            "<a href=#fit>fit</a><a href=#pairs>measured vs fitted</a><a href=#renders>renders</a>"
            "<a href=#stages>stages</a></nav>")
    page = (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{_CSS}</style></head><body>{head}{''.join(body)}</body></html>\n")
    atomic_write_text(path, page)
    return path
