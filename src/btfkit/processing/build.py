"""Cube building: dataset + calibration → BTF cube, streamed.

For every (camera, light): decode each bracket (linear, 2×2 CFA binning),
subtract the dark frame, merge the brackets (noise-optimal HDR, exposure
ratios checked against the pixels), each photosite of a 2×2 block apart,
divide by the flat field, rectify onto the texel grid (each channel the
mean of its photosites wholly inside the texel), convert to the BTF value of DESIGN.md

    BTF = L / E_n,   L = rate / k_cam,   E_n = I / d²

(rate: DN/s above black at the reference gain; k_cam: the camera's response,
DN/s per unit radiance per channel, from the calibration; I: the light's
intensity; d: the texel–light distance; the value includes cos θ_i), and
convert white-balanced camera RGB to the working space (:mod:`.colour`).
Optionally the cube is resampled onto a canonical direction set
(:mod:`.resample`).

Streaming and memory.  Pairs run in a process pool, at most 2 × workers in
flight; each finished (camera, light) image is written at once to the
cube's staging file (:class:`btfkit.store.cube.CubeWriter`), which is then
rechunked block by block, after the pool has shut down.  Peak memory is
therefore about the larger of

    workers × one pair (its decoded brackets, float32, plus the merge's
              float64 temporaries: ≈ (7·B + 32)·H/2·W/2·4 bytes, B brackets)
  + 2 × workers finished texel images (rows·cols·3 float32)        (pairs)

    3 × ``memory_bytes`` (one staging block, zarr's contiguous and
              compressed copies of its chunks)                     (rechunk)

plus, with resampling, the per-texel direction maps ((V + L)·rows·cols·3
float32) and each process's interpreter and libraries, independent of the
number of (camera, light) pairs.  Measured for a 256² × 81 × 81 RGB cube
(4.8 GiB float32) from 1280 × 960 images with 2 workers: 954 MiB for the
whole process tree (docs/processing.md).  Disk: the staging file (the
cube's uncompressed size) until the end.
"""

from __future__ import annotations

import errno
import functools
import os
import threading
import warnings
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import ProcessingConfig
from ..errors import DataError
from ..geometry import bonn81, vector_to_spherical
from ..store.calibration import Calibration, noise_model_of
from ..store.cube import (MASK_DARK, MASK_INVALID, MASK_SATURATED, MASK_SHADOWED, MASK_UNRESOLVED, MASK_UNSEEN,
                          ImageStaging, create_cube)
from ..store.dataset import Dataset, file_problem
from ..workers import process_pool, stop_on_signals
from .calframes import CalibrationFrames, load_calibration_frames
from .colour import apply_colour_transform, chart_transform_of, colour_transform_for
from .hdr import merge_brackets
from .options import ProcessingOptions
from .raw import decode_raw
from .rectify import (cfa_channel_offsets, flag_at, pixel_texels, project_texels, sample_channels_at, texel_directions,
                      texel_site_means)
from .resample import resample_block

__all__ = ["PairJob", "PairResult", "process_pair", "build_cube", "cube_inputs", "noise_model_from_rig"]


def noise_model_from_rig(rig: dict, calibration: Calibration | None = None) -> tuple[float | None, float]:
    """(gain e⁻/DN, read noise DN) for the HDR weights: the calibration's
    measured sensor noise (its ``noise`` section, ``btfkit calibrate noise``)
    when it has one, else what the dataset's rig states; (None, 0) when
    neither says."""
    measured = noise_model_of(calibration) if calibration is not None else None
    if measured is not None:
        return measured
    sensor = (rig.get("sim") or {}).get("sensor") or {}
    gain = sensor.get("gain_e_per_dn")
    if not gain:
        return None, 0.0
    return float(gain), float(sensor.get("read_noise_e", 0.0)) / float(gain)


@dataclass
class PairJob:
    camera_index: int
    light_index: int
    files: list[str]
    exposures_s: list[float]
    calibration: Calibration
    camera_id: str
    light_id: str
    gain_e_per_dn: float | None
    read_noise_dn: float
    options: ProcessingOptions = ProcessingOptions()
    dark_frames: tuple[str, ...] = ()
    flat_fields: tuple[str, ...] = ()
    listed: tuple[tuple[int, str], ...] = ()  # (size, sha256) of each file as the manifest lists it


@dataclass
class PairResult:
    """One (camera, light): values (R, C, 3) float32, mask (R, C) uint8,
    the colour transform used and how it was chosen, and warnings raised."""

    camera_index: int
    light_index: int
    values: np.ndarray
    mask: np.ndarray
    colour_matrix: np.ndarray
    colour_source: str
    warnings: list[str]

    def __iter__(self):  # (v, l, values, mask), as process_pair returned before
        return iter((self.camera_index, self.light_index, self.values, self.mask))


class WorkerFrames:
    """The dark and flat frames one worker process holds: one camera's at a time (a worker's pairs come
    camera by camera), loaded once; its threads may ask for different cameras' frames at once."""

    def __init__(self):
        self._key: tuple | None = None
        self._frames: CalibrationFrames | None = None
        self._lock = threading.Lock()

    def get(self, job: PairJob) -> CalibrationFrames:
        key = (job.camera_id, job.dark_frames, job.flat_fields)
        with self._lock:
            if self._frames is None or self._key != key:
                self._frames = load_calibration_frames(job.dark_frames, job.flat_fields,
                                                       source=f"camera {job.camera_id}", planes=True)
                self._key = key
            return self._frames


#: this process's calibration frames, as a worker (each worker process has its own)
_WORKER_FRAMES = WorkerFrames()


def _calibration_frames(job: PairJob) -> CalibrationFrames:
    return _WORKER_FRAMES.get(job)


def process_pair(job: PairJob) -> PairResult:
    """One (camera, light) → texel values and mask (see the module docstring)."""
    opt = job.options
    cal = job.calibration
    cc = cal.camera(job.camera_id)
    lc = cal.light(job.light_id)
    for f, (size, sha256) in zip(job.files, job.listed):
        problem = file_problem(f, size, sha256)
        if problem:  # the pixels would be processed as if intact
            raise DataError(f"{f}: {problem}; see `btfkit dataset verify`")
    raws = [decode_raw(f, saturation_fraction=opt.saturation_margin) for f in job.files]
    for r, f in zip(raws, job.files):
        if r.rgb.shape[:2] != (cc.camera.height // 2, cc.camera.width // 2):
            raise DataError(
                f"{f}: image is {r.rgb.shape[1] * 2}×{r.rgb.shape[0] * 2}, calibration of {job.camera_id} says "
                f"{cc.camera.width}×{cc.camera.height}"
            )
    frames = _calibration_frames(job) if (job.dark_frames or job.flat_fields) else CalibrationFrames()
    # every photosite of a 2×2 block apart (``planes``), so that rectification can use each where it was measured
    images = [frames.subtract_dark(r.planes, t, f) for r, t, f in zip(raws, job.exposures_s, job.files)]
    isos = [r.iso for r in raws]
    relative_gain = [iso / opt.reference_iso for iso in isos] if all(isos) else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hdr = merge_brackets(
            images, [r.saturated for r in raws], job.exposures_s,
            gain_e_per_dn=job.gain_e_per_dn, read_noise_dn=job.read_noise_dn,
            black_clipped=[r.black_clipped for r in raws], relative_gain=relative_gain,
            ratio_policy=opt.exposure_ratio, ratio_tolerance=opt.exposure_ratio_tolerance,
            names=[Path(f).name for f in job.files],
        )
    notes = [f"{job.camera_id}/{job.light_id}: {w.message}" for w in caught]
    rate = frames.divide_flat(hdr.rate, job.files[0])
    chart = chart_transform_of(cal, job.camera_id, opt.working_space) if opt.colour_matrix == "calibration" else None
    matrix, how = colour_transform_for(raws[0], opt.working_space, opt.colour_matrix, opt.chromatic_adaptation, chart)
    grid = cal.grid
    variance = None if hdr.variance is None else frames.divide_flat(frames.divide_flat(hdr.variance))
    values, (saturated, dark, invalid), unresolved = _rectified(rate, variance, raws[0].pattern, cc.camera, grid,
                                                                (hdr.saturated, hdr.dark, hdr.invalid))
    _, seen = project_texels(cc.camera, grid)
    wr, _ = texel_directions(grid, cc.camera.centre)
    wi, dist_l = texel_directions(grid, lc.position)
    e_n = lc.intensity[None, None, :] / (dist_l**2)[..., None]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        btf = values / np.asarray(cc.radiometric)[None, None, :] / e_n
    bad = ~np.all(np.isfinite(btf), axis=-1)
    btf = apply_colour_transform(np.where(np.isfinite(btf), btf, 0.0), matrix)
    mask = np.zeros(seen.shape, dtype=np.uint8)
    seen &= wr[..., 2] > np.cos(np.deg2rad(opt.max_view_theta_deg))
    mask[~seen] |= MASK_UNSEEN
    mask[seen & saturated] |= MASK_SATURATED
    mask[seen & dark] |= MASK_DARK
    mask[seen & unresolved] |= MASK_UNRESOLVED
    mask[wi[..., 2] <= 0] |= MASK_SHADOWED
    mask[seen & (bad | invalid)] |= MASK_INVALID
    return PairResult(job.camera_index, job.light_index, btf.astype(np.float32), mask, matrix, how, notes)


def _rectified(planes, variance, pattern, camera, grid, flags):
    """Texel values (rows, cols, 3) of a merged rate image given per photosite (``planes``, its ``variance``
    or None), per flag image whether the texel inherits it, and which texels are unresolved: each channel
    the mean of its photosites wholly inside the texel.  A channel with none there (a texel narrower than
    about 3 pixels): sampled bilinearly at its CFA site (flagged by its bilinear neighbours) where the texel
    sits in smooth surroundings; beside a step, the texel's green times that channel's ratio to green in
    its neighbours on the step's near side (:func:`_from_neighbours`); unresolved where there is no such
    neighbour (:mod:`.rectify`)."""
    texel_of_pixel = pixel_texels(camera, grid)
    shape = (grid.rows, grid.cols)
    values, counts, flagged = texel_site_means(planes, pattern, texel_of_pixel, shape, flags)
    short = counts == 0
    some = short.any(axis=-1)
    if not some.any():
        return values, flagged, some
    px_full, _ = project_texels(camera, grid)
    offsets = cfa_channel_offsets(pattern)
    pattern = np.asarray(pattern)
    sites = [[2 * a + b for a in range(2) for b in range(2) if pattern[a, b] == ch] for ch in range(3)]
    bilinear = sample_channels_at(np.stack([planes[..., i].mean(-1) for i in sites], axis=-1), px_full, offsets)
    for i, f in enumerate(flags):
        near = np.any([flag_at(f, (px_full - off) / 2.0) for off in offsets], axis=0)
        flagged[i] = flagged[i] | (some & near)
    whole = values
    values = np.where(short, bilinear, values)
    if variance is None:
        var_g = np.zeros(shape)
    else:  # a whole-photosite mean's variance, or a bilinear sample's (at most the binned pixels' own)
        var_mean = texel_site_means(variance, pattern, texel_of_pixel, shape)[0][..., 1] / np.maximum(counts[..., 1], 1)
        var_binned = np.stack([variance[..., i].mean(-1) / len(i) for i in sites], axis=-1)
        var_g = np.where(short[..., 1], sample_channels_at(var_binned, px_full, offsets)[..., 1], var_mean)
    smooth = _smooth_axes(values[..., 1], var_g)
    beside = some & ~smooth.all(axis=0)
    values, unresolved = _from_neighbours(values, whole, short & beside[..., None], smooth)
    return values, flagged, unresolved


_AXES = ((0, 1), (1, 0), (1, 1), (1, -1))  # along a row, a column and the two diagonals


def _shifted(a, dr: int, dc: int):
    """a[r + dr, c + dc] (NaN outside)."""
    k = max(abs(dr), abs(dc), 1)
    p = np.pad(np.asarray(a, dtype=np.float64), k, constant_values=np.nan)
    R, C = np.shape(a)
    return p[k + dr : k + dr + R, k + dc : k + dc + C]


def _smooth_axes(g, var_g, k: float = 5.0):
    """(4, rows, cols) bool: along each of :data:`_AXES`, the green means ``g`` (their variance ``var_g``)
    of a texel and its two neighbours lie on a straight line within ``k`` standard deviations of their noise,
    |g₋ + g₊ − 2g| ≤ k·√(var₋ + var₊ + 4 var) (False with a neighbour missing, at the sample's edge, or not
    finite).  Across a smooth change (a highlight) a bilinear sample at each channel's own CFA site is right
    to first order; beside a step it blends the neighbour into each channel by a different amount."""
    out = []
    for dr, dc in _AXES:
        d2 = _shifted(g, -dr, -dc) + _shifted(g, dr, dc) - 2 * np.asarray(g, dtype=np.float64)
        v = _shifted(var_g, -dr, -dc) + _shifted(var_g, dr, dc) + 4 * np.asarray(var_g, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            out.append(np.abs(d2) <= k * np.sqrt(v))
    return np.stack(out)


def _from_neighbours(values, whole, missing, smooth):
    """Channels ``missing`` (rows, cols, 3) of texels beside a step, each the texel's own green times the
    mean ratio of that channel to green, both from whole photosites, of its neighbours along the axes on
    which it is ``smooth`` (no step between them: the same surface, the same colour), or where they have
    none, of the texels after them (the texel between smooth along the axis too).  A texel whose green
    is not from whole photosites, or with no such neighbour, keeps its value and is returned as unresolved."""
    values = values.copy()
    unresolved = np.zeros(missing.shape[:2], dtype=bool)
    g = whole[..., 1]
    for ch in (0, 2, 1):
        need = missing[..., ch]
        if not need.any():
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = whole[..., ch] / g
        total, n = np.zeros(need.shape), np.zeros(need.shape)
        for far in (1, 2):  # the next texel along a smooth axis, or where it has none, the one after
            for ok, (dr, dc) in zip(smooth, _AXES):
                for sign in (1, -1):
                    r = _shifted(ratio, far * sign * dr, far * sign * dc)
                    use = ok & np.isfinite(r) & (n == 0 if far == 2 else True)
                    if far == 2:  # no step between: the texel in between smooth along the axis as well
                        use &= _shifted(ok, sign * dr, sign * dc) > 0
                    total += np.where(use, r, 0.0)
                    n += use
        got = need & (n > 0) & np.isfinite(g)
        values[..., ch] = np.where(got, g * total / np.maximum(n, 1), values[..., ch])
        unresolved |= need & ~got
    return values, unresolved


def _paths(dataset: Dataset, paths) -> tuple[str, ...]:
    return tuple(str(p if Path(p).is_absolute() else Path(dataset.path) / p) for p in paths)


def _nominal_deg(vectors) -> list:
    th, ph = vector_to_spherical(np.asarray(vectors, dtype=np.float64))
    return np.rad2deg(np.stack([th, ph], -1)).round(6).tolist()


def _dask_results(jobs, scheduler):
    """process_pair over ``jobs`` on a Dask cluster (an address or a
    ``distributed.Client``), as they finish, at most 2 × its threads in
    flight.  Each pair is computed by the same function from the same job,
    so the cube does not depend on where pairs ran; workers must see the
    dataset under the same paths (a shared file system)."""
    from distributed import as_completed

    from ..workers import dask_client

    with dask_client(scheduler, "processing: scheduler") as client:
        slots = max(1, 2 * sum(client.nthreads().values()))
        it = iter(jobs)
        pending = as_completed([client.submit(process_pair, job, pure=False) for job in _take(it, slots)])
        for fut in pending:
            yield fut.result()
            fut.release()
            nxt = next(it, None)
            if nxt is not None:
                pending.add(client.submit(process_pair, nxt, pure=False))


def _take(it, n):
    for _ in range(n):
        job = next(it, None)
        if job is None:
            return
        yield job


def _results(jobs, workers: int, scheduler=None):
    """process_pair over ``jobs``, as they finish, at most 2 × workers in
    flight (on the Dask cluster ``scheduler`` when given)."""
    if scheduler is not None:
        yield from _dask_results(jobs, scheduler)
        return
    if workers == 1:
        yield from map(process_pair, jobs)
        return
    with process_pool(workers) as pool:  # its workers end with this process, or when this stops
        pending = set()
        it = iter(jobs)
        for job in it:
            pending.add(pool.submit(process_pair, job))
            if len(pending) >= 2 * workers:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield fut.result()
                nxt = next(it, None)
                if nxt is not None:
                    pending.add(pool.submit(process_pair, nxt))


def _disk_full_is_one_line(build):
    """A full disk (or a file-size limit) while building is the one-line
    error, not a traceback; SIGTERM ends the build as an exception does
    (its temporary folder removed, its workers stopped)."""
    @functools.wraps(build)
    def wrapper(dataset, calibration, out_path, *args, **kwargs):
        try:
            with stop_on_signals():
                return build(dataset, calibration, out_path, *args, **kwargs)
        except OSError as e:
            if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
                raise DataError(f"{out_path}: cannot write the cube: {e.strerror} (nothing was written there; free "
                                "some space and run the same command again)") from None
            raise
    return wrapper


def cube_inputs(dataset: Dataset, calibration: Calibration, config=None, *, cameras=None, lights=None,
                gain_e_per_dn: float | None = None, read_noise_dn: float = 0.0) -> dict:
    """What a cube is built from, as :func:`build_cube` records it (cube
    attrs ``inputs``): the dataset's manifest (sha256 of its file), the
    calibration's content (its dated ``created`` field left out), the
    options, the camera and light selection and the noise model, and one
    ``digest`` of them all.  Two builds with equal digests give the same
    cube."""
    import hashlib
    import json

    opt = ProcessingOptions.from_config(config)
    manifest = Path(dataset.path) / "manifest.json"
    try:
        manifest_sha = hashlib.sha256(manifest.read_bytes()).hexdigest()
    except OSError as e:
        raise DataError(f"{manifest}: cannot read it: {e.strerror}") from None
    cal = {k: v for k, v in calibration.to_dict().items() if k != "created"}
    out = {
        "manifest_sha256": manifest_sha,
        "calibration_sha256": hashlib.sha256(json.dumps(cal, sort_keys=True).encode()).hexdigest(),
        "options": json.loads(json.dumps(opt.model_dump(), default=str)),
        "cameras": list(cameras) if cameras else None,
        "lights": list(lights) if lights else None,
        "noise": [None if gain_e_per_dn is None else float(gain_e_per_dn), float(read_noise_dn)],
    }
    out["digest"] = hashlib.sha256(json.dumps(out, sort_keys=True).encode()).hexdigest()
    return out


def _selection(dataset: Dataset, calibration: Calibration, opt: ProcessingOptions, cameras, lights):
    """The cameras and lights the cube is built from, in the calibration's order; every frame's camera and
    light must be calibrated, and calibration frames must belong to a chosen camera."""
    have_cams = {f.camera for f in dataset.frames}
    have_lights = {f.light for f in dataset.frames}
    for cid in sorted(have_cams):
        calibration.camera(cid)  # a frame from an uncalibrated camera is an error
    for lid in sorted(have_lights):
        calibration.light(lid)
    cams = cameras or [c.id for c in calibration.cameras if c.id in have_cams]
    lts = lights or [l.id for l in calibration.lights if l.id in have_lights]
    if not cams or not lts:
        raise DataError(f"{dataset.path}: the dataset has no frames")
    if opt.colour_matrix == "calibration":
        for cid in cams:  # a camera without a usable chart fit fails before any work
            chart_transform_of(calibration, cid, opt.working_space)
    for cid in list(opt.dark_frames) + list(opt.flat_fields):
        if cid not in cams:
            raise DataError(f"processing: calibration frames given for camera {cid!r}, which is not in {dataset.path}")
    return cams, lts


def _pair_jobs(dataset: Dataset, calibration: Calibration, opt: ProcessingOptions, cams, lts, gain_e_per_dn,
               read_noise_dn) -> list[PairJob]:
    """One job per (camera, light), view-major."""
    jobs = []
    for v, cid in enumerate(cams):
        for l, lid in enumerate(lts):
            frames = dataset.frames_for(cid, lid)
            if not frames:
                raise DataError(f"{dataset.path}: no frame for camera {cid}, light {lid}")
            gain, read_noise = noise_model_of(calibration, cid) or (gain_e_per_dn, read_noise_dn)
            jobs.append(PairJob(
                v, l, [str(dataset.frame_path(f)) for f in frames], [f.exposure_s for f in frames],
                calibration, cid, lid, gain, read_noise, opt,
                _paths(dataset, opt.dark_frames.get(cid, ())), _paths(dataset, opt.flat_fields.get(cid, ())),
                tuple((f.size, f.sha256) for f in frames),
            ))
    return jobs


def _write_measured_directions(writer, grid, cams, lts, view_centres, light_positions, attrs: dict) -> None:
    """Per-texel view and light directions of the measured cameras and lights (no resampling)."""
    for v, c in enumerate(view_centres):
        writer.write_view_dirs(v, texel_directions(grid, c)[0])
    for l, p in enumerate(light_positions):
        writer.write_light_dirs(l, texel_directions(grid, p)[0])
    attrs.update(view_ids=cams, light_ids=lts, view_theta_phi_deg=_nominal_deg(view_centres),
                 light_theta_phi_deg=_nominal_deg(light_positions))


def _resample_into(writer, sink, grid, opt: ProcessingOptions, targets, cams, lts, view_centres, light_positions,
                   attrs: dict, step) -> None:
    """The measured images of ``sink`` resampled block by block onto ``targets`` (views and lights), written
    to the cube with their directions; ``step()`` after each block."""
    vd = np.stack([texel_directions(grid, c)[0] for c in view_centres]).astype(np.float32)
    ld = np.stack([texel_directions(grid, p)[0] for p in light_positions]).astype(np.float32)
    nominal_v = np.array([c / np.linalg.norm(c) for c in view_centres])
    nominal_l = np.array([p / np.linalg.norm(p) for p in light_positions])
    for b, (r0, r1, c0, c1) in enumerate(sink.blocks):
        values, mask = sink.read_block(b)
        out_v, out_m = resample_block(
            values, mask, vd[:, r0:r1, c0:c1], ld[:, r0:r1, c0:c1], targets, targets,
            method=opt.resample_interpolation, max_angle_deg=opt.resample_max_angle_deg,
            nominal_views=nominal_v, nominal_lights=nominal_l)
        writer.write_tile(r0, c0, out_v, out_m)
        step()
    sink.remove()
    for i, d in enumerate(targets):
        writer.write_view_dirs(i, d)
        writer.write_light_dirs(i, d)
    names = [f"bonn81-{i:02d}" for i in range(len(targets))]
    attrs.update(view_ids=names, light_ids=names, view_theta_phi_deg=_nominal_deg(targets),
                 light_theta_phi_deg=_nominal_deg(targets),
                 resampled={"to": "bonn81", "interpolation": opt.resample_interpolation,
                            "measured_view_ids": cams, "measured_light_ids": lts,
                            "measured_view_theta_phi_deg": _nominal_deg(view_centres),
                            "measured_light_theta_phi_deg": _nominal_deg(light_positions)})


@_disk_full_is_one_line
def build_cube(
    dataset: Dataset,
    calibration: Calibration,
    out_path,
    *,
    config: ProcessingConfig | ProcessingOptions | None = None,
    cameras: list[str] | None = None,
    lights: list[str] | None = None,
    gain_e_per_dn: float | None = None,
    read_noise_dn: float = 0.0,
    workers: int | None = None,
    progress=None,
    on_warning=None,
    scheduler=None,
):
    """Build the cube for every (camera, light) with frames in ``dataset``,
    streaming it to ``out_path`` (memory bound in the module docstring).

    Parameters
    ----------
    dataset : Dataset
        The opened capture dataset.
    calibration : Calibration
        Cameras, lights and the texel grid; every camera and light with frames must be in it.
    out_path : path
        Where the cube (zarr) is written; it must not exist.
    config : ProcessingConfig or ProcessingOptions, optional
        The processing options (default: the defaults).
    cameras, lights : list of str, optional
        A selection of ids (default: every one with frames, in the calibration's order).
    gain_e_per_dn, read_noise_dn : float, optional
        The sensor's noise model (:func:`noise_model_from_rig`); a camera
        whose noise the calibration holds (``btfkit calibrate noise``) uses
        its own instead.
    workers : int, optional
        Local processes (default: all cores).
    progress : callable, optional
        ``progress(done, total)`` after each pair and each rechunked block.
    on_warning : callable, optional
        ``on_warning(message)`` for each warning (exposure ratios; default: :func:`warnings.warn`).
    scheduler : str or distributed.Client, optional
        A Dask scheduler address ("tcp://host:8786") or a client on which
        the pairs run instead of local processes (the same cube).

    Returns
    -------
    Cube
        The opened cube.
    """
    opt = ProcessingOptions.from_config(config)
    cams, lts = _selection(dataset, calibration, opt, cameras, lights)
    jobs = _pair_jobs(dataset, calibration, opt, cams, lts, gain_e_per_dn, read_noise_dn)
    attrs = {
        "working_space": opt.working_space,
        "cos_included": True,
        "pitch_m": calibration.grid.pitch,
        "units_note": "BTF value sr^-1 from DN/s at ISO %g" % opt.reference_iso,
        "source": str(dataset.path),
        "session_id": dataset.session_id,
        "inputs": cube_inputs(dataset, calibration, opt, cameras=cameras, lights=lights,
                              gain_e_per_dn=gain_e_per_dn, read_noise_dn=read_noise_dn),
    }
    if opt.resample_to not in ("none", "bonn81"):
        raise DataError(f"processing.resample_to: {opt.resample_to!r} is not 'none' or 'bonn81'")
    warn = on_warning or (lambda msg: warnings.warn(msg, stacklevel=4))
    return _stream(calibration, opt, cams, lts, jobs, attrs, out_path, workers or os.cpu_count() or 1, scheduler,
                   progress, warn)


def _stream(calibration: Calibration, opt: ProcessingOptions, cams, lts, jobs, attrs: dict, out_path, workers: int,
            scheduler, progress, warn):
    """Run the pair jobs into the cube's staging (or, when resampling, a measured staging that is resampled
    block by block), write directions and attributes, commit; the opened cube."""
    grid = calibration.grid
    V, L = len(cams), len(lts)
    view_centres = [calibration.camera(c).camera.centre for c in cams]
    light_positions = [calibration.light(l).position for l in lts]
    resampling = opt.resample_to != "none"
    targets = bonn81().vectors if resampling else None
    shape = (len(targets), len(targets), grid.rows, grid.cols, 3) if resampling else (V, L, grid.rows, grid.cols, 3)
    colour_sources = {}
    with create_cube(out_path, shape, tile=opt.tile, block_bytes=opt.memory_bytes) as writer:
        sink = ImageStaging(writer.scratch("measured"), (V, L, grid.rows, grid.cols, 3), opt.tile,
                            block_bytes=opt.memory_bytes) if resampling else writer.staging
        total = len(jobs) + len(sink.blocks)
        done = 0

        def step():
            nonlocal done
            done += 1
            if progress:
                progress(done, total)

        for res in _results(jobs, workers, scheduler):
            sink.write_image(res.camera_index, res.light_index, res.values, res.mask)
            colour_sources.setdefault(cams[res.camera_index], res.colour_source)
            for msg in res.warnings:
                warn(msg)
            step()
        if not resampling:
            _write_measured_directions(writer, grid, cams, lts, view_centres, light_positions, attrs)
        else:
            _resample_into(writer, sink, grid, opt, targets, cams, lts, view_centres, light_positions, attrs, step)
        attrs["colour"] = {"matrix_source": colour_sources, "chromatic_adaptation": opt.chromatic_adaptation}
        writer.set_attrs(attrs)
        cube = writer.commit(progress=(lambda d, t: progress(len(jobs) + d, total)) if progress and not resampling else None)
    return cube
