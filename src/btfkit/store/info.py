"""What a session, cube, fit or calibration file holds (``btfkit info``).

:func:`describe` says what ``path`` is and summarises it as a JSON-ready
dict; :func:`format_info` writes that dict as text; :func:`write_sheet`
draws a thumbnail sheet of a cube or a fit.

Cubes are read tile by tile (one chunk of every direction at a time), so
memory is a few tiles whatever the cube's size: mask counts by reason
(:func:`btfkit.store.cube.mask_statistics`), value ranges per channel over
the valid samples (minimum, maximum, mean and percentiles from a histogram
of 40 bins per decade, so a percentile is good to about 6 %), and per view
and per light the valid fraction and the largest value.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np

from ..errors import DataError, FormatError
from .calibration import CALIBRATION_FORMAT, INTRINSICS_FORMAT, noise_model_of, read_calibration, read_intrinsics
from .cube import CUBE_FORMAT, BtfCube, mask_statistics, open_cube
from .dataset import DATASET_FORMAT, open_dataset, sha256_file
from .fit import FIT_FORMAT, read_fit
from .tonemap import auto_exposure, brightest, display_encode, shoulder

__all__ = ["KINDS", "detect", "describe", "describe_cube", "describe_fit", "describe_session",
           "describe_calibration", "cube_value_ranges", "format_info", "tone_map", "write_sheet"]

KINDS = ("session", "cube", "fit", "calibration", "intrinsics")

_EXPECTED = ("a session (dataset folder with manifest.json), a cube (zarr folder with format btfkit-cube), "
             "a fit (folder with params.zarr) or a calibration JSON")


def _json_format(path: Path) -> str | None:
    """The ``format`` of a small JSON object file, or None."""
    try:
        if path.stat().st_size > 64 << 20:
            return None
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    return d.get("format") if isinstance(d, dict) and isinstance(d.get("format"), str) else None


def detect(path) -> tuple[str, Path]:
    """What ``path`` is, and the path to open.

    Parameters
    ----------
    path : path

    Returns
    -------
    (str, Path)
        One of :data:`KINDS`, and the folder or file to open.

    Raises
    ------
    FormatError
        One line naming ``path`` and what was expected.
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such file or folder (expected {_EXPECTED})")
    if path.is_dir():
        if (path / "manifest.json").is_file():
            return "session", path
        if (path / "params.zarr").is_dir():
            return "fit", path
        if (path / "zarr.json").is_file():
            fmt = _json_format(path / "zarr.json")
            attrs_fmt = None
            try:
                meta = json.loads((path / "zarr.json").read_text(encoding="utf-8"))
                attrs_fmt = (meta.get("attributes") or {}).get("format") if isinstance(meta, dict) else None
            except (OSError, UnicodeDecodeError, ValueError, RecursionError, AttributeError):
                pass
            if attrs_fmt == CUBE_FORMAT:
                return "cube", path
            if attrs_fmt == FIT_FORMAT:
                return "fit", path.parent
            raise FormatError(f"{path}: a zarr folder whose attrs.format is {attrs_fmt or fmt!r}, "
                              f"not {CUBE_FORMAT!r} or {FIT_FORMAT!r} (expected {_EXPECTED})")
        raise FormatError(f"{path}: a folder with no manifest.json, params.zarr or zarr.json (expected {_EXPECTED})")
    fmt = _json_format(path)
    if fmt == CALIBRATION_FORMAT:
        return "calibration", path
    if fmt == INTRINSICS_FORMAT:
        return "intrinsics", path
    if fmt == DATASET_FORMAT:
        return "session", path.parent
    what = f"a JSON file of format {fmt!r}" if fmt else "not a JSON file with a btfkit format"
    raise FormatError(f"{path}: {what} (expected {_EXPECTED})")


def describe(path, *, progress=None) -> dict:
    """What ``path`` is and what it holds (see the module doc).

    Parameters
    ----------
    path : path
        A session, cube, fit, calibration or intrinsics file.
    progress : callable, optional
        ``progress(done, total)`` while a cube's tiles are read.

    Returns
    -------
    dict
        With ``kind`` and ``path``, and what that kind describes.
    """
    kind, where = detect(path)
    if kind == "session":
        return describe_session(where)
    if kind == "cube":
        return describe_cube(open_cube(where), progress=progress)
    if kind == "fit":
        return describe_fit(where)
    return describe_calibration(where)


# -- numbers -----------------------------------------------------------------
def _stats(a: np.ndarray) -> dict:
    """min, max, mean, median of the finite entries of ``a`` (None when none)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    f = a[np.isfinite(a)]
    out: dict[str, float | int | None] = {"min": None, "max": None, "mean": None, "median": None}
    if f.size:
        out = {"min": float(f.min()), "max": float(f.max()), "mean": float(f.mean()), "median": float(np.median(f))}
    if f.size != a.size:
        out["non_finite"] = int(a.size - f.size)
    return out


def _dir_bytes(path: Path) -> int:
    total = 0
    for folder, _dirs, files in os.walk(path):
        for name in files:
            try:
                total += os.stat(os.path.join(folder, name)).st_size
            except OSError:
                pass
    return total


# -- cubes -------------------------------------------------------------------
_DECADES = (-8, 8)  # histogram range of |values| in decades
_PER_DECADE = 40


def _percentiles(hist: np.ndarray, count: int, lo: float, hi: float) -> dict:
    """p1, p50, p99 and p99.9 of ``count`` values from their log histogram (bins of :data:`_PER_DECADE`
    per decade from 10^_DECADES[0], one bin below and one above), clamped to the range seen."""
    n_bins = (_DECADES[1] - _DECADES[0]) * _PER_DECADE
    cum = np.cumsum(hist)
    out = {}
    for q in (1, 50, 99, 99.9):
        k = int(np.searchsorted(cum, q / 100 * count))
        if k == 0:
            val = 0.0  # zero or negative
        elif k > n_bins:
            val = hi
        else:  # geometric centre of bin k-1, clamped to the range seen
            val = 10 ** (_DECADES[0] + (k - 0.5) / _PER_DECADE)
        out[f"p{q:g}"] = float(np.clip(val, lo, hi))
    return out


def cube_value_ranges(cube: BtfCube, progress=None) -> dict:
    """Value ranges of a cube's valid samples (mask 0), read tile by tile.

    Parameters
    ----------
    cube : BtfCube
    progress : callable, optional

    Returns
    -------
    dict
        Per channel count, min, max, mean, approximate percentiles; per
        (view, light) valid count and largest value.
    """
    V, L, R, C, CH = cube.shape
    n_bins = (_DECADES[1] - _DECADES[0]) * _PER_DECADE
    hist = np.zeros((CH, n_bins + 2), np.int64)  # [≤ 10^lo (zero, negative), bins…, > 10^hi]
    lo = np.full(CH, np.inf)
    hi = np.full(CH, -np.inf)
    total = np.zeros(CH)
    count = np.zeros(CH, np.int64)
    non_finite = np.zeros(CH, np.int64)
    negative = np.zeros(CH, np.int64)
    pair_valid = np.zeros((V, L), np.int64)
    pair_max = np.full((V, L), -np.inf)
    tiles = list(cube.tiles())
    for i, (r0, r1, c0, c1) in enumerate(tiles):
        values, mask, _wi, _wr = cube.read_tile(r0, r1, c0, c1)
        for v in range(V):  # a view at a time: temporaries of L × tile texels, not the whole tile
            valid = mask[v] == 0
            pair_valid[v] += np.count_nonzero(valid, axis=(1, 2))
            for ch in range(CH):
                x = values[v, ..., ch]
                finite = np.isfinite(x)
                ok = valid & finite
                non_finite[ch] += int(np.count_nonzero(valid) - np.count_nonzero(ok))
                pair_max[v] = np.maximum(pair_max[v], np.where(ok, x, -np.inf).max(axis=(1, 2)))
                x = x[ok]
                if not x.size:
                    continue
                lo[ch] = min(lo[ch], float(x.min()))
                hi[ch] = max(hi[ch], float(x.max()))
                total[ch] += float(x.sum(dtype=np.float64))
                count[ch] += x.size
                negative[ch] += int(np.count_nonzero(x < 0))
                with np.errstate(divide="ignore", invalid="ignore"):
                    e = (np.log10(np.maximum(x, np.float32(1e-30))) - _DECADES[0]) * _PER_DECADE
                idx = np.clip(np.floor(e), -1, n_bins).astype(np.int64) + 1
                hist[ch] += np.bincount(idx, minlength=n_bins + 2)
        del values, mask  # before the next tile is read
        if progress is not None:
            progress(i + 1, len(tiles))
    names = list(cube.attrs.get("channels") or [f"c{i}" for i in range(CH)])
    channels = {}
    for ch in range(CH):
        entry: dict[str, float | int | None] = {"valid_samples": int(count[ch]), "min": None, "max": None,
                                               "mean": None}
        if count[ch]:
            entry.update(min=float(lo[ch]), max=float(hi[ch]), mean=float(total[ch] / count[ch]))
            entry.update(_percentiles(hist[ch], int(count[ch]), float(lo[ch]), float(hi[ch])))
        entry["negative"] = int(negative[ch])
        entry["non_finite_valid"] = int(non_finite[ch])
        channels[names[ch] if ch < len(names) else f"c{ch}"] = entry
    per_texels = R * C
    view_ids = _ids(cube.attrs.get("view_ids"), V, "v")
    light_ids = _ids(cube.attrs.get("light_ids"), L, "l")
    with np.errstate(invalid="ignore"):
        views = [{"id": view_ids[v], "valid_fraction": float(pair_valid[v].sum() / (L * per_texels)),
                  "max": _finite_or_none(pair_max[v].max())} for v in range(V)]
        lights = [{"id": light_ids[l], "valid_fraction": float(pair_valid[:, l].sum() / (V * per_texels)),
                   "max": _finite_or_none(pair_max[:, l].max())} for l in range(L)]
    return {"channels": channels, "views": views, "lights": lights,
            "empty_pairs": int(np.count_nonzero(pair_valid == 0))}


def _finite_or_none(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def _ids(ids, n: int, prefix: str) -> list[str]:
    if isinstance(ids, list) and len(ids) == n:
        return [str(i) for i in ids]
    return [f"{prefix}{i}" for i in range(n)]


def _summarise_attrs(attrs: dict, skip=()) -> dict:
    """The attributes, long lists shortened to their length (the text view)."""
    out = {}
    for k, v in attrs.items():
        if k in skip:
            continue
        if isinstance(v, list) and len(v) > 8:
            out[k] = f"[{len(v)} entries]"
        elif isinstance(v, dict) and len(json.dumps(v, default=str)) > 200:
            out[k] = f"{{{len(v)} keys}}"
        else:
            out[k] = v
    return out


def describe_cube(cube: BtfCube, *, progress=None) -> dict:
    """Shape, attributes, chunking and records, mask statistics by reason,
    value ranges per channel, per-view and per-light summaries.

    Parameters
    ----------
    cube : BtfCube
    progress : callable, optional

    Returns
    -------
    dict
    """
    from .chunks import RECORD_ATTR

    V, L, R, C, CH = cube.shape
    n_tiles = len(list(cube.tiles()))
    done = [0]

    def step(i, n):  # two passes over the tiles, one progress
        done[0] += 1
        if progress is not None:
            progress(done[0], 2 * n_tiles)

    stats = mask_statistics(cube, progress=step)
    ranges = cube_value_ranges(cube, progress=step)
    recorded = {name: getattr(cube, name).attrs.get(RECORD_ATTR) is not None for name in ("data", "mask")}
    attrs = {k: v for k, v in cube.attrs.items()}
    return {
        "kind": "cube",
        "path": str(cube.path),
        "shape": {"views": V, "lights": L, "rows": R, "cols": C, "channels": CH},
        "tile": cube.tile,
        "tiles": n_tiles,
        "dtype": str(cube.data.dtype),
        "bytes_on_disk": _dir_bytes(Path(cube.path)),
        "bytes_uncompressed": int(V * L * R * C * (4 * CH + 1)),
        "chunk_records": recorded,
        "attributes": attrs,
        "mask": stats,
        "values": ranges,
    }


# -- fits --------------------------------------------------------------------
def _floats_per_texel(fit) -> float:
    """Floats per texel as the representation choice counts them, for a fit
    that did not record its own: coefficients (+ 1 cluster index) + lobe
    parameters + the floats of every shared table H spread over the texels.
    Lobes: ρ_d and ρ_s per channel, C (3) and n per lobe (ρ_d alone without
    lobes; a hybrid's one grey ρ_s, C and n per lobe; none for a factorized
    or local basis)."""
    p = fit.params
    R, C, CH = p.rho_d.shape
    K = p.n_lobes
    model = fit.model
    if model in ("factorized", "local"):
        n = 0.0
    elif model == "hybrid":
        n = float(1 + 4 * K if K else 0)
    else:
        n = float(CH + (CH + 4 * K if K else 0))
    if fit.basis is not None:
        n += fit.basis.floats_per_texel() + fit.basis.basis_floats() / max(R * C, 1)
    elif fit.residual_s is not None:
        n += int(np.prod(fit.residual_s.shape[2:])) + fit.residual_h.size / max(R * C, 1)
    return float(n)


def describe_fit(path) -> dict:
    """Model, representation, ranks, floats per texel, parameter ranges.

    Parameters
    ----------
    path : path
        The fit folder.

    Returns
    -------
    dict
    """
    path = Path(path)
    fit = read_fit(path)
    p = fit.params
    R, C, CH = p.rho_d.shape
    K = p.n_lobes
    summary: dict = fit.attrs["summary"] if isinstance(fit.attrs.get("summary"), dict) else {}
    params = {}
    for name, a in (("rho_d", p.rho_d), ("rho_s", p.rho_s)):
        params[name] = {f"c{ch}": _stats(a[..., ch]) for ch in range(CH)}
    lc, ln = np.asarray(p.lobe_c), np.asarray(p.lobe_n)
    for j in range(K):
        params[f"lobe{j}"] = {"Cx": _stats(lc[..., j, 0]), "Cy": _stats(lc[..., j, 1]), "Cz": _stats(lc[..., j, 2]),
                              "n": _stats(ln[..., j])}
    errors = {"rmse": _stats(fit.rmse), "rel_rmse": _stats(fit.rel_rmse)}
    maps = {}
    for name, a in fit.maps.items():
        a = np.asarray(a)
        if a.dtype.kind in "iub":
            maps[name] = {str(k): int(v) for k, v in sorted(Counter(a.reshape(-1).tolist()).items())}
        else:
            maps[name] = _stats(a)
    basis = None
    if fit.basis is not None:
        b = fit.basis
        basis = {"groups": [list(g) for g in b.groups], "clusters": int(b.n_clusters), "rank": int(b.rank),
                 "ranks_per_group": [int(s.shape[-1]) for s in b.s],
                 "directions": [int(b.view_dirs.shape[0]), int(b.light_dirs.shape[0])]}
    return {
        "kind": "fit",
        "path": str(path),
        "model": fit.model,
        "representation": fit.attrs.get("representation") or summary.get("chosen") or fit.model,
        "mode": fit.attrs.get("mode"),
        "solver": fit.attrs.get("solver"),
        "criterion": fit.attrs.get("criterion"),
        "texels": {"rows": R, "cols": C, "channels": CH},
        "n_lobes": K,
        "residual_rank": fit.residual_rank,
        "basis": basis,
        "floats_per_texel": float(summary.get("floats_per_texel", _floats_per_texel(fit))),
        "pitch_m": fit.pitch_m,
        "cos_included": fit.cos_included,
        "working_space": fit.attrs.get("working_space"),
        "source": fit.attrs.get("source"),
        "bytes_on_disk": _dir_bytes(path),
        "parameters": params,
        "errors": errors,
        "maps": maps,
        "summary": {k: v for k, v in summary.items() if k != "candidates"},
        "candidates": len(summary.get("candidates") or []),
        "attributes": {k: v for k, v in fit.attrs.items() if k != "summary"},
    }


# -- sessions ----------------------------------------------------------------
def _journal(path: Path) -> dict:
    events: Counter[str] = Counter()
    bad, last_end, started = 0, None, None
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    e = json.loads(line)
                except ValueError:
                    bad += 1
                    continue
                if not isinstance(e, dict):
                    bad += 1
                    continue
                ev = str(e.get("event"))
                events[ev] += 1
                if ev in ("session_start", "created") and started is None:
                    started = e.get("time") or e.get("t")
                if ev == "session_end":
                    last_end = e
    except FileNotFoundError:
        return {"present": False}
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    out = {"present": True, "events": dict(events), "unreadable_lines": bad}
    if last_end is not None:
        out["last_end"] = {k: v for k, v in last_end.items() if k != "event"}
    return out


def describe_session(path) -> dict:
    """Frames, brackets and exposures per camera and per light, pairs done
    and planned, the calibration it carries, saturation when recorded.

    Parameters
    ----------
    path : path

    Returns
    -------
    dict
    """
    path = Path(path)
    ds = open_dataset(path)
    m = ds.manifest
    cams: dict[str, dict] = {}
    lights: dict[str, dict] = {}
    for f in ds.frames:
        for table, key, other in ((cams, f.camera, f.light), (lights, f.light, f.camera)):
            e = table.setdefault(key, {"frames": 0, "bytes": 0, "pairs": set(), "exposure_s": [math.inf, -math.inf],
                                       "iso": set(), "serial": set()})
            e["frames"] += 1
            e["bytes"] += int(f.size)
            e["pairs"].add(other)
            e["exposure_s"] = [min(e["exposure_s"][0], f.exposure_s), max(e["exposure_s"][1], f.exposure_s)]
            e["iso"].add(int(f.iso))
            if table is cams:
                e["serial"].add(f.serial)
    done = ds.pairs_done
    saturated = [dict(e) for e in (m.get("saturated_pairs") or []) if isinstance(e, dict)]
    sat_by: dict[str, Counter[str]] = {"camera": Counter(), "light": Counter()}
    for e in saturated:
        sat_by["camera"][str(e.get("camera"))] += 1
        sat_by["light"][str(e.get("light"))] += 1

    def finish(table, kind, other_kind):
        out = []
        for key in sorted(table):
            e = table[key]
            brackets = [len(ds.frames_for(key, o) if kind == "camera" else ds.frames_for(o, key)) for o in e["pairs"]]
            row = {"id": key, "frames": e["frames"], "bytes": e["bytes"], f"{other_kind}s": len(e["pairs"]),
                   "brackets": [min(brackets), max(brackets)], "exposure_s": e["exposure_s"], "iso": sorted(e["iso"]),
                   "saturated_pairs": int(sat_by[kind][key])}
            if kind == "camera":
                row["serial"] = sorted(e["serial"])
            out.append(row)
        return out

    planned = ds.planned_pairs()
    cal_file = path / "calibration.json"
    calibration = {"present": cal_file.is_file()}
    if isinstance(m.get("calibration"), dict):
        calibration.update(m["calibration"])
    if cal_file.is_file():
        calibration["sha256_now"] = sha256_file(cal_file)
        if "sha256" in calibration:
            calibration["intact"] = calibration["sha256"] == calibration["sha256_now"]
    rig = ds.rig if isinstance(ds.rig, dict) else {}
    return {
        "kind": "session",
        "path": str(path),
        "session_id": m.get("session_id"),
        "sample_id": m.get("sample_id"),
        "created": m.get("created"),
        "updated": m.get("updated"),
        "rig": rig.get("name") if isinstance(rig.get("name"), str) else None,
        "frames": len(ds.frames),
        "bytes": int(sum(f.size for f in ds.frames)),
        "captured": [min(times), max(times)] if (times := [f.captured_at for f in ds.frames if f.captured_at]) else None,
        "pairs": {"planned": len(planned), "done": len(done),
                  "missing": sorted(f"{c}/{l}" for c, l in planned if (c, l) not in done)[:20]},
        "cameras": finish(cams, "camera", "light"),
        "lights": finish(lights, "light", "camera"),
        "saturated": saturated,
        "calibration": calibration,
        "journal": _journal(path / "journal.jsonl"),
        "report": next((str(path / n) for n in ("report.txt", "report.json", "report.html") if (path / n).is_file()), None),
    }


# -- calibration files -------------------------------------------------------
def _theta_phi_deg(v) -> list[float]:
    v = np.asarray(v, dtype=np.float64)
    r = float(np.linalg.norm(v))
    if r == 0:
        return [0.0, 0.0]
    return [math.degrees(math.acos(max(-1.0, min(1.0, v[2] / r)))), math.degrees(math.atan2(v[1], v[0])) % 360.0]


def describe_calibration(path) -> dict:
    """Cameras (intrinsics, where they stand, reprojection RMS and
    uncertainty), lights (positions with their σ), the sample grid.

    Parameters
    ----------
    path : path

    Returns
    -------
    dict
    """
    path = Path(path)
    kind, _ = detect(path)
    raw = json.loads(path.read_text(encoding="utf-8"))
    if kind == "intrinsics":
        cams = read_intrinsics(path)
        return {"kind": "intrinsics", "path": str(path), "created": raw.get("created"),
                "cameras": [_intrinsics_row(c) for c in cams]}
    cal = read_calibration(path)
    cameras: list[dict] = []
    for c in cal.cameras:
        cam = c.camera
        centre = cam.centre
        row = {"id": c.id, "serial": c.serial, "size": [cam.width, cam.height],
               "fx": float(cam.K[0, 0]), "fy": float(cam.K[1, 1]), "cx": float(cam.K[0, 2]), "cy": float(cam.K[1, 2]),
               "dist": [float(x) for x in cam.dist], "centre_m": [float(x) for x in centre],
               "distance_m": float(np.linalg.norm(centre)), "theta_phi_deg": _theta_phi_deg(centre),
               "radiometric": [float(x) for x in c.radiometric]}
        if c.stats:
            row["stats"] = dict(c.stats)
        if c.covariance is not None:
            sig = np.sqrt(np.clip(np.diag(c.covariance), 0, None))
            row["sigma"] = {n: float(s) for n, s in zip(c.covariance_params, sig)}
        cameras.append(row)
    lights = []
    for l in cal.lights:
        row = {"id": l.id, "position_m": [float(x) for x in l.position], "distance_m": float(np.linalg.norm(l.position)),
               "theta_phi_deg": _theta_phi_deg(l.position), "intensity": [float(x) for x in l.intensity]}
        if l.covariance is not None:
            row["position_sigma_mm"] = [float(s) * 1e3 for s in np.sqrt(np.clip(np.diag(l.covariance), 0, None))]
        lights.append(row)
    rms = [c["stats"]["rms_px"] for c in cameras if isinstance(c.get("stats", {}).get("rms_px"), (int, float))]
    return {
        "kind": "calibration",
        "path": str(path),
        "version": raw.get("version"),
        "created": raw.get("created"),
        "source": cal.source,
        "sample": {"rows": cal.grid.rows, "cols": cal.grid.cols, "pitch_m": float(cal.grid.pitch)},
        "cameras": cameras,
        "lights": lights,
        "rms_px": {"max": max(rms), "mean": float(np.mean(rms))} if rms else None,
        "uncertainty": any("stats" in c or "sigma" in c for c in cameras) or any("position_sigma_mm" in l for l in lights),
        "noise": {cid: {"gain_e_per_dn": g, "read_noise_dn": r} for cid in (cal.noise or {}).get("cameras", {})
                  for g, r in [noise_model_of(cal, cid) or (None, None)]},
        "lights_measured": sorted((cal.lights_radiometry or {}).get("lights", {})),
        "colour": {cid: {"method": r.get("label", r["method"]), "working_space": r["working_space"],
                         "delta_e_2000_median": (r.get("delta_e_2000") or {}).get("median")}
                   for cid, r in (cal.colour or {}).get("cameras", {}).items()},
    }


def _intrinsics_row(c) -> dict:
    out = {}
    for k, v in vars(c).items():
        if isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif hasattr(v, "K"):
            out.update(size=[v.width, v.height], fx=float(v.K[0, 0]), fy=float(v.K[1, 1]),
                       cx=float(v.K[0, 2]), cy=float(v.K[1, 2]), dist=[float(x) for x in v.dist])
        elif isinstance(v, (str, int, float, bool, list, dict)) or v is None:
            out[k] = v
    return out


# -- text ----------------------------------------------------------------------
def _g(x, digits: int = 4) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _range(s: dict) -> str:
    if s.get("min") is None:
        return "no finite values"
    text = f"{_g(s['min'])} … {_g(s['max'])} (mean {_g(s['mean'])}, median {_g(s['median'])})"
    if s.get("non_finite"):
        text += f", {s['non_finite']} non-finite"
    return text


def format_info(info: dict) -> str:
    """The text ``btfkit info`` prints.

    Parameters
    ----------
    info : dict
        A :func:`describe` result.

    Returns
    -------
    str
    """
    return {"cube": _text_cube, "fit": _text_fit, "session": _text_session,
            "calibration": _text_calibration, "intrinsics": _text_intrinsics}[info["kind"]](info)


def _text_cube(d: dict) -> str:
    s = d["shape"]
    lines = [f"cube {d['path']}",
             f"  shape          {s['views']} views × {s['lights']} lights × {s['rows']}×{s['cols']} texels × "
             f"{s['channels']} channels ({d['dtype']}), tiles of {d['tile']}×{d['tile']} texels ({d['tiles']})",
             f"  size           {_bytes(d['bytes_on_disk'])} on disk, {_bytes(d['bytes_uncompressed'])} uncompressed",
             "  chunk records  " + ", ".join(f"{k} {'yes' if v else 'none (absent chunks read as empty)'}"
                                            for k, v in d["chunk_records"].items())]
    lines.append("  attributes")
    for k, v in _summarise_attrs(d["attributes"], skip=("mask_bits",)).items():
        lines.append(f"    {k:<22} {json.dumps(v, default=str) if not isinstance(v, str) else v}")
    m = d["mask"]
    lines.append(f"  mask           {m['valid']} of {m['samples']} samples valid ({100 * m['valid_fraction']:.3g} %)")
    for name, r in m["reasons"].items():
        lines.append(f"    {name:<12} {r['count']:>12}  {100 * r['fraction']:8.4f} %")
    lines.append("  values (valid samples)          min          p1         p50         p99       p99.9         max        mean")
    for name, c in d["values"]["channels"].items():
        if not c["valid_samples"]:
            lines.append(f"    {name:<8} no valid samples")
            continue
        row = "".join(f" {_g(c.get(k)):>11}" for k in ("min", "p1", "p50", "p99", "p99.9", "max", "mean"))
        extra = ""
        if c["negative"] or c["non_finite_valid"]:
            extra = f"   ({c['negative']} negative, {c['non_finite_valid']} non-finite marked valid)"
        lines.append(f"    {name:<19}{row}{extra}")
    for kind in ("views", "lights"):
        rows = d["values"][kind]
        worst = sorted(rows, key=lambda r: r["valid_fraction"])[:3]
        vf = [r["valid_fraction"] for r in rows]
        lines.append(f"  per {kind[:-1]:<10} valid {100 * min(vf):.3g} … {100 * max(vf):.3g} %; least valid: "
                     + ", ".join(f"{r['id']} ({100 * r['valid_fraction']:.3g} %)" for r in worst))
    if d["values"]["empty_pairs"]:
        lines.append(f"  {d['values']['empty_pairs']} (view, light) pairs have no valid sample")
    return "\n".join(lines)


def _text_fit(d: dict) -> str:
    t = d["texels"]
    rep = d["representation"]
    lines = [f"fit {d['path']}",
             f"  model          {d['model']}" + (f" (chosen: {rep})" if rep != d["model"] else "")
             + (f", mode {d['mode']}" if d.get("mode") else "") + (f", solver {d['solver']}" if d.get("solver") else "")
             + (f", criterion {d['criterion']}" if d.get("criterion") else ""),
             f"  texels         {t['rows']}×{t['cols']} × {t['channels']} channels, pitch {_g(d['pitch_m'])} m, "
             f"{d.get('working_space') or '?'}, cos θ_i {'included' if d['cos_included'] else 'not included'}",
             f"  size           {_g(d['floats_per_texel'])} floats per texel; {_bytes(d['bytes_on_disk'])} on disk",
             f"  lobes          {d['n_lobes']}; residual rank {d['residual_rank']}"]
    if d["basis"]:
        b = d["basis"]
        lines.append(f"  basis          {b['clusters']} cluster(s), ranks {b['ranks_per_group']} over channel groups "
                     f"{b['groups']}, tabulated over {b['directions'][0]} × {b['directions'][1]} directions")
    if d.get("source"):
        lines.append(f"  source         {d['source']}")
    lines.append("  parameters")
    for name, comps in d["parameters"].items():
        for comp, s in comps.items():
            lines.append(f"    {name + ' ' + comp:<14} {_range(s)}")
    lines.append("  errors")
    for name, s in d["errors"].items():
        lines.append(f"    {name:<14} {_range(s)}")
    if d["maps"]:
        lines.append("  maps")
        for name, v in d["maps"].items():
            text = ", ".join(f"{k}: {n}" for k, n in v.items()) if "min" not in v else _range(v)
            lines.append(f"    {name:<14} {text}")
    s = d["summary"]
    if s:
        keys = [k for k in ("median_rel_rmse", "rms", "floats_per_texel", "chosen", "elapsed_s") if k in s]
        if keys:
            lines.append("  summary        " + ", ".join(f"{k} {_g(s[k])}" for k in keys)
                         + (f"; {d['candidates']} candidates tried" if d["candidates"] else ""))
    return "\n".join(lines)


def _text_session(d: dict) -> str:
    p = d["pairs"]
    lines = [f"session {d['path']}",
             f"  id             {d['session_id']} (sample {d['sample_id']}), rig {d['rig'] or '?'}, created {d['created']}",
             f"  frames         {d['frames']} ({_bytes(d['bytes'])}); (camera, light) pairs {p['done']} of "
             f"{p['planned']} planned done" + (f"; captured {d['captured'][0]} … {d['captured'][1]}" if d.get("captured") else "")]
    if p["missing"]:
        lines.append(f"  not done       {', '.join(p['missing'])}" + (" …" if p["planned"] - p["done"] > 20 else ""))
    j = d["journal"]
    if j.get("present"):
        end = j.get("last_end")
        lines.append(f"  journal        {sum(j['events'].values())} events"
                     + (f", last end: {end.get('status')}" if end else ", no session_end (unfinished?)")
                     + (f", {j['unreadable_lines']} unreadable lines" if j["unreadable_lines"] else ""))
    c = d["calibration"]
    if c.get("present"):
        lines.append("  calibration    calibration.json" + (f" ({c['origin']})" if c.get("origin") else "")
                     + (f", from {c['source_path']}" if c.get("source_path") else "")
                     + (", sha256 matches the manifest" if c.get("intact") else
                        ", sha256 DIFFERS from the manifest" if c.get("intact") is False else ""))
    else:
        lines.append("  calibration    none in the dataset (process needs --calibration)")
    for kind, other in (("cameras", "lights"), ("lights", "cameras")):
        lines.append(f"  {kind:<14} {'frames':>7} {other:>7} {'brackets':>9} {'exposure (s)':>21} {'ISO':>9}  saturated pairs")
        for r in d[kind]:
            b = r["brackets"]
            e = r["exposure_s"]
            lines.append(f"    {r['id']:<12} {r['frames']:>7} {r[other]:>7} {b[0] if b[0] == b[1] else f'{b[0]}–{b[1]}':>9} "
                         f"{_g(e[0], 3):>10} … {_g(e[1], 3):<8} {','.join(map(str, r['iso'])):>9}  {r['saturated_pairs']}")
    if d["saturated"]:
        lines.append(f"  saturated      {len(d['saturated'])} pair(s) left saturated at their shortest exposure:")
        for e in d["saturated"][:20]:
            frac = e.get("fraction")
            lines.append(f"    camera {e.get('camera')} / light {e.get('light')}: "
                         + (f"{100 * frac:.2f} %" if isinstance(frac, (int, float)) else "?")
                         + (f" at {1e3 * e['shortest_s']:.3g} ms" if isinstance(e.get("shortest_s"), (int, float)) else "")
                         + (f" ({e['stop']})" if e.get("stop") else ""))
    if d.get("report"):
        lines.append(f"  report         {d['report']}")
    return "\n".join(lines)


def _text_calibration(d: dict) -> str:
    s = d["sample"]
    lines = [f"calibration {d['path']}",
             f"  version {d['version']}, created {d.get('created') or '?'}, source {d.get('source') or '?'}",
             f"  sample         {s['rows']}×{s['cols']} texels at {_g(s['pitch_m'])} m",
             f"  cameras        {len(d['cameras'])}"
             + (f"; reprojection RMS max {_g(d['rms_px']['max'], 3)} px, mean {_g(d['rms_px']['mean'], 3)} px"
                if d["rms_px"] else "; no reprojection statistics (ground truth or version 1)")]
    for c in d["cameras"]:
        th, ph = c["theta_phi_deg"]
        line = (f"    {c['id']:<10} {c['size'][0]}×{c['size'][1]}  f {_g(c['fx'], 5)}/{_g(c['fy'], 5)} px  "
                f"at θ {th:.1f}° φ {ph:.1f}°, {c['distance_m']:.3f} m")
        st = c.get("stats") or {}
        if "rms_px" in st:
            line += f"  RMS {_g(st['rms_px'], 3)} px"
        for key, label, unit in (("projection_sigma_rms_px", "σ proj", "px"), ("centre_sigma_mm", "σ centre", "mm"),
                                 ("rotation_sigma_deg", "σ rot", "°")):
            if isinstance(st.get(key), (int, float)):
                line += f"  {label} {_g(st[key], 3)} {unit}"
        lines.append(line)
    for cid, n in (d.get("noise") or {}).items():
        lines.append(f"    {cid:<10} noise: gain {_g(n['gain_e_per_dn'], 4)} e-/DN, read noise {_g(n['read_noise_dn'], 3)} DN "
                     "(measured)")
    for cid, c in (d.get("colour") or {}).items():
        de = c["delta_e_2000_median"]
        lines.append(f"    {cid:<10} colour: {c['method']} → {c['working_space']}"
                     + (f", held-out CIEDE2000 median {de:.2f} on the chart" if isinstance(de, (int, float)) else ""))
    measured = d.get("lights_measured") or []
    lines.append(f"  lights         {len(d['lights'])}"
                 + (f"; intensities of {len(measured)} measured on a white reference" if measured else ""))
    for l in d["lights"]:
        th, ph = l["theta_phi_deg"]
        line = f"    {l['id']:<10} at θ {th:.1f}° φ {ph:.1f}°, {l['distance_m']:.3f} m, intensity {_g(l['intensity'][0], 4)}"
        if "position_sigma_mm" in l:
            line += f"  σ position {max(l['position_sigma_mm']):.3g} mm (largest axis)"
        lines.append(line)
    return "\n".join(lines)


def _text_intrinsics(d: dict) -> str:
    lines = [f"intrinsics {d['path']}" + (f", created {d['created']}" if d.get("created") else "")]
    for c in d["cameras"]:
        lines.append("    " + ", ".join(f"{k} {_g(v) if not isinstance(v, list) else v}" for k, v in c.items()
                                        if not isinstance(v, dict)))
    return "\n".join(lines)


# -- sheets --------------------------------------------------------------------
def tone_map(x: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Linear RGB (..., 3) → display sRGB in [0, 1], nothing clipped: the
    preview transform of renders (:func:`btfkit.store.tonemap.display_encode`):
    the exposure that puts the valid pixels' log-average luminance at the
    key 0.18, the filmic curve, and above a knee the logarithmic shoulder
    that brings the brightest valid channel W to code 254.

    Parameters
    ----------
    x : ndarray
        (..., 3) linear values.
    valid : ndarray of bool, optional
        Which pixels count for the exposure and W (default: the finite ones).

    Returns
    -------
    image : ndarray
        In [0, 1].
    curve : dict
        ``exposure``, ``white`` (W, linear), ``knee`` (linear, where the
        shoulder starts; None without one) and ``curve`` ("filmic").

    Examples
    --------
    >>> img, c = tone_map(np.array([[0.0, 0.0, 0.0], [0.18, 0.18, 0.18]]))
    >>> round(c["exposure"], 6), img.round(3).tolist()
    (1.0, [[0.0, 0.0, 0.0], [0.553, 0.553, 0.553]])
    """
    x = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(x).all(-1)
    if valid is not None:
        ok &= np.broadcast_to(valid, ok.shape)
    x = np.where(np.isfinite(x), np.maximum(x, 0.0), 0.0)
    exposure = auto_exposure(x[ok])
    white = brightest(x[ok] * exposure)
    if not white > 0:
        return np.zeros_like(x), {"exposure": exposure, "white": 0.0, "knee": None, "curve": "filmic"}
    bend = shoulder(white)
    shown = display_encode(x * exposure, "filmic", white)
    return shown, {"exposure": exposure, "white": white / exposure, "knee": None if bend is None else bend[0] / exposure,
                   "curve": "filmic"}


def _pick(n: int, k: int) -> list[int]:
    """k indices spread evenly over 0 … n-1 (all when n ≤ k)."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (k - 1))) for i in range(k)}) if k > 1 else [0]


def _cube_thumbnails(cube: BtfCube, views, lights, size: int, progress=None):
    """Box-filtered thumbnails (len(views), len(lights), h, w, 3) of the valid
    samples and the fraction of valid samples per thumbnail pixel, read tile
    by tile with only the chosen (view, light) pairs."""
    V, L, R, C, CH = cube.shape
    f = max(1, math.ceil(max(R, C) / size))
    h, w = -(-R // f), -(-C // f)
    nv, nl = len(views), len(lights)
    acc = np.zeros((nv, nl, 3, h * w))
    cnt = np.zeros((nv, nl, h * w))
    tot = np.zeros(h * w)
    chans = [0, 0, 0] if CH == 1 else [0, 1, 2] if CH >= 3 else [0, 1, 1]
    tiles = list(cube.tiles())
    for i, (r0, r1, c0, c1) in enumerate(tiles):
        sel = (views, lights, slice(r0, r1), slice(c0, c1))
        values = np.asarray(cube.data.get_orthogonal_selection(sel + (slice(None),)), dtype=np.float64)[..., chans]
        valid = (np.asarray(cube.mask.get_orthogonal_selection(sel)) == 0) & np.isfinite(values).all(-1)
        rr = (np.arange(r0, r1) // f)[:, None]
        cc = (np.arange(c0, c1) // f)[None, :]
        flat = (rr * w + cc).reshape(-1)
        vals = np.where(valid[..., None], values, 0.0).reshape(nv, nl, -1, 3)
        ok = valid.reshape(nv, nl, -1).astype(np.float64)
        for v in range(nv):
            for l in range(nl):
                for ch in range(3):
                    acc[v, l, ch] += np.bincount(flat, vals[v, l, :, ch], minlength=h * w)
                cnt[v, l] += np.bincount(flat, ok[v, l], minlength=h * w)
        tot += np.bincount(flat, minlength=h * w)
        if progress is not None:
            progress(i + 1, len(tiles))
    with np.errstate(invalid="ignore", divide="ignore"):
        img = np.moveaxis(acc / cnt[:, :, None], 2, -1).reshape(nv, nl, h, w, 3)
    counts = cnt.reshape(nv, nl, h, w)
    return np.where(counts[..., None] > 0, img, 0.0), counts / tot.reshape(h, w)


def write_sheet(path, out, *, max_views: int = 6, max_lights: int = 8, thumb: int = 160, progress=None) -> dict:
    """A PNG thumbnail sheet of a cube or of a fit.

    A cube's is a grid of (view, light) images labelled with their ids and
    nominal directions, one tone mapping for all (:func:`tone_map`); a fit's
    shows its parameter maps.

    Parameters
    ----------
    path : path
        The cube or fit.
    out : path
        The PNG.
    max_views, max_lights : int
        The most rows and columns of a cube's sheet.
    thumb : int
        Thumbnail side in pixels.
    progress : callable, optional

    Returns
    -------
    dict
        What was drawn.
    """
    kind, where = detect(path)
    if kind == "cube":
        return _cube_sheet(open_cube(where), out, max_views, max_lights, thumb, progress)
    if kind == "fit":
        return _fit_sheet(where, out)
    raise FormatError(f"{path}: a {kind}; --sheet draws a cube or a fit")


def _figure(rows: int, cols: int, panel_in: float, top_in: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(cols * panel_in + 0.9, rows * panel_in + top_in), squeeze=False)
    return plt, fig, axes


def _save(plt, fig, out) -> None:
    from .atomic import atomic_path

    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _cube_sheet(cube: BtfCube, out, max_views, max_lights, thumb, progress) -> dict:
    from .export import cube_nominal_directions

    V, L, R, C, _ = cube.shape
    views, lights = _pick(V, max_views), _pick(L, max_lights)
    img, frac = _cube_thumbnails(cube, views, lights, thumb, progress)
    shown, tone = tone_map(img, frac > 0)
    masked = np.array([0.55, 0.0, 0.55])  # no valid sample: a colour no tone-mapped BTF value has here
    shown = np.where((frac > 0)[..., None], shown, masked)
    vdeg, ldeg = cube_nominal_directions(cube)
    vids, lids = _ids(cube.attrs.get("view_ids"), V, "v"), _ids(cube.attrs.get("light_ids"), L, "l")
    nv, nl = len(views), len(lights)
    pw = 1.6  # inches per thumbnail across; its height follows the texel grid
    ph = pw * min(max(R / C, 0.25), 4.0)
    left, right, top, bottom, gap = 0.85, 0.1, 1.0, 0.1, 0.06  # inches: row labels, titles, spacing
    width, height = left + right + nl * pw + (nl - 1) * gap, top + bottom + nv * ph + (nv - 1) * gap
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nv, nl, figsize=(width, height), squeeze=False,
                             gridspec_kw=dict(left=left / width, right=1 - right / width, top=1 - top / height,
                                              bottom=bottom / height, wspace=gap / pw, hspace=gap / ph))
    for i, v in enumerate(views):
        for j, l in enumerate(lights):
            ax = axes[i, j]
            ax.imshow(shown[i, j], interpolation="nearest", aspect="auto")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"light {lids[l]}\nθ {ldeg[l, 0]:.0f}° φ {ldeg[l, 1]:.0f}°", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"view {vids[v]}\nθ {vdeg[v, 0]:.0f}° φ {vdeg[v, 1]:.0f}°", fontsize=8)
    fig.suptitle(f"{cube.path.name}: {V} views × {L} lights × {R}×{C} texels (shown: {len(views)} × {len(lights)})\n"
                 + f"tone: the render previews' (key 0.18 at exposure {tone['exposure']:.3g}, filmic"
                 + (f", logarithmic above {tone['knee']:.3g} sr⁻¹" if tone["knee"] is not None else "")
                 + f"), nothing clipped: the maximum {tone['white']:.4g} sr⁻¹ at code 254 at most; magenta = no valid sample",
                 fontsize=9, y=1 - 0.08 / height, va="top")
    _save(plt, fig, out)
    return {"kind": "cube", "out": str(out), "views": views, "lights": lights, "tone": tone,
            "thumbnail": list(img.shape[2:4])}


def _fit_panels(fit) -> list[tuple[str, np.ndarray, str]]:
    """(title, image, how): RGB maps are tone mapped, scalar maps coloured."""
    p = fit.params
    # a factorized or local fit stores zero lobes: no ρ maps to show
    panels = [(t, a, "rgb") for t, a in (("ρ_d (diffuse)", np.asarray(p.rho_d)), ("ρ_s (specular)", np.asarray(p.rho_s)))
              if np.any(a != 0)]
    lc, ln = np.asarray(p.lobe_c), np.asarray(p.lobe_n)
    for j in range(p.n_lobes):
        panels.append((f"lobe {j}: exponent n", ln[..., j], "log"))
        for k, name in enumerate("xyz"):
            panels.append((f"lobe {j}: C{name}", lc[..., j, k], "signed"))
    panels += [("RMSE", np.asarray(fit.rmse), "scalar"), ("relative RMSE", np.asarray(fit.rel_rmse), "scalar")]
    for name in ("n_lobes", "status", "criterion"):
        if name in fit.maps and np.isfinite(np.asarray(fit.maps[name], float)).any():
            panels.append((name, np.asarray(fit.maps[name], float), "scalar"))
    if fit.basis is not None:
        b = fit.basis
        if b.n_clusters > 1:
            panels.append(("basis cluster", np.asarray(b.cluster, float), "scalar"))
        for g, s in enumerate(b.s):
            for i in range(min(3, s.shape[-1])):
                panels.append((f"basis group {g}: s{i}" + (" (ch 0)" if s.shape[2] > 1 else ""), s[..., 0, i], "signed"))
    elif fit.residual_s is not None:
        for i in range(min(3, fit.residual_s.shape[-1])):
            panels.append((f"residual s{i} (RGB)", fit.residual_s[..., :3, i], "signed_rgb"))
    return panels


def _fit_sheet(path, out) -> dict:
    fit = read_fit(path)
    panels = _fit_panels(fit)
    cols = 4
    rows = -(-len(panels) // cols)
    plt, fig, axes = _figure(rows, cols, 2.4, 0.6)
    for ax in axes.reshape(-1):
        ax.set_axis_off()
    for ax, (title, a, how) in zip(axes.reshape(-1), panels):
        a = np.asarray(a, dtype=np.float64)
        finite = a[np.isfinite(a)]
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
        if how == "rgb":
            shown, tone = tone_map(a if a.shape[-1] >= 3 else np.repeat(a[..., :1], 3, -1))
            ax.imshow(shown[..., :3], interpolation="nearest")
            title += f"\nthe previews' curve, max {tone['white']:.3g}"
        elif how == "signed_rgb":
            m = float(np.abs(finite).max()) if finite.size else 1.0
            ax.imshow(0.5 + 0.5 * np.clip(a / (m or 1.0), -1, 1), interpolation="nearest")
            title += f"\n±{m:.3g} → 0/1"
        else:
            import matplotlib.colors as mcolors

            lo = float(finite.min()) if finite.size else 0.0
            hi = float(finite.max()) if finite.size else 1.0
            if how == "signed":
                m = max(abs(lo), abs(hi)) or 1.0
                im = ax.imshow(a, cmap="RdBu_r", vmin=-m, vmax=m, interpolation="nearest")
            elif how == "log" and lo > 0 and hi / lo > 10:
                im = ax.imshow(a, cmap="viridis", norm=mcolors.LogNorm(vmin=lo, vmax=hi), interpolation="nearest")
            else:
                im = ax.imshow(a, cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1, interpolation="nearest")
            if hi == lo:
                title += f" (all {lo:g})"
            cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
            cb.ax.tick_params(labelsize=7)
        ax.set_title(title, fontsize=8)
    R, C = fit.params.rho_d.shape[:2]
    fig.suptitle(f"{Path(path).name}: {fit.model} fit, {R}×{C} texels, {fit.params.n_lobes} lobe(s), "
                 f"residual rank {fit.residual_rank}", fontsize=10)
    fig.tight_layout()
    _save(plt, fig, out)
    return {"kind": "fit", "out": str(out), "panels": [t for t, _a, _h in panels]}
