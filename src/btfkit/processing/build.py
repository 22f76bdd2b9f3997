"""Cube building: dataset + calibration → BTF cube.

For every (camera, light): decode each bracket (linear, 2×2 CFA binning),
merge the brackets (noise-optimal HDR), rectify onto the texel grid, and
convert to the BTF value of DESIGN.md

    BTF = L / E_n,   L = rate / k_cam,   E_n = I / d²

where rate is DN above black per second, k_cam the camera's radiometric
response (DN/s per unit radiance, per channel; from the calibration), I the
light's intensity and d the texel–light distance.  The value then includes
cos θ_i (it is what a flat sample reflects); ``cos_included`` is recorded.

Work is spread over processes, one (camera, light) pair per task; memory is
the cube itself (V·L·R·C·3 float32) plus one decoded image set per worker.
"""

from __future__ import annotations

import os
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..config import ProcessingConfig
from ..errors import DataError
from ..geometry import vector_to_spherical
from ..store.calibration import Calibration
from ..store.cube import MASK_INVALID, MASK_SATURATED, MASK_SHADOWED, MASK_UNSEEN, write_cube
from ..store.dataset import Dataset
from .hdr import merge_exposures
from .raw import decode_raw
from .rectify import cfa_channel_offsets, flag_at, project_texels, sample_channels_at, texel_directions

__all__ = ["PairJob", "process_pair", "build_cube", "noise_model_from_rig"]


def noise_model_from_rig(rig: dict) -> tuple[float | None, float]:
    """(gain e⁻/DN, read noise DN) of the sensor a dataset's rig states, for
    the HDR weights; (None, 0) when the rig states none."""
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


def process_pair(job: PairJob):
    """One (camera, light) → (values (R, C, 3), mask (R, C) uint8)."""
    cal = job.calibration
    cc = cal.camera(job.camera_id)
    lc = cal.light(job.light_id)
    raws = [decode_raw(f) for f in job.files]
    for r, f in zip(raws, job.files):
        if r.rgb.shape[:2] != (cc.camera.height // 2, cc.camera.width // 2):
            raise DataError(
                f"{f}: image is {r.rgb.shape[1] * 2}×{r.rgb.shape[0] * 2}, calibration of {job.camera_id} says "
                f"{cc.camera.width}×{cc.camera.height}"
            )
    rate, all_sat, _ = merge_exposures(
        [r.rgb for r in raws],
        [r.saturated for r in raws],
        job.exposures_s,
        gain_e_per_dn=job.gain_e_per_dn,
        read_noise_dn=job.read_noise_dn,
    )
    grid = cal.grid
    px_full, seen = project_texels(cc.camera, grid)
    offsets = cfa_channel_offsets(raws[0].pattern)
    values = sample_channels_at(rate, px_full, offsets)
    # a texel is saturated if any channel's bilinear neighbours are
    sat = np.any([flag_at(all_sat, (px_full - off) / 2.0) for off in offsets], axis=0)
    wi, dist_l = texel_directions(grid, lc.position)
    e_n = lc.intensity[None, None, :] / (dist_l**2)[..., None]
    btf = values / np.asarray(cc.radiometric)[None, None, :] / e_n
    mask = np.zeros(seen.shape, dtype=np.uint8)
    mask[~seen] |= MASK_UNSEEN
    mask[sat & seen] |= MASK_SATURATED
    mask[wi[..., 2] <= 0] |= MASK_SHADOWED
    bad = ~np.all(np.isfinite(btf), axis=-1)
    mask[bad & seen] |= MASK_INVALID
    btf = np.where(np.isfinite(btf), btf, 0.0)
    return job.camera_index, job.light_index, btf.astype(np.float32), mask


def build_cube(
    dataset: Dataset,
    calibration: Calibration,
    out_path,
    *,
    config: ProcessingConfig | None = None,
    cameras: list[str] | None = None,
    lights: list[str] | None = None,
    gain_e_per_dn: float | None = None,
    read_noise_dn: float = 0.0,
    workers: int | None = None,
    progress=None,
):
    """Build the cube for every (camera, light) with frames in ``dataset``.

    ``progress(done, total)`` is called after each pair.  Returns the opened cube.
    """
    config = config or ProcessingConfig()
    if not config.cos_included:
        raise DataError("processing: cos_included = false is not supported yet (the measured value includes cos θ_i)")
    # calibration order, restricted to what the dataset holds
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
    grid = calibration.grid
    jobs = []
    for v, cid in enumerate(cams):
        for l, lid in enumerate(lts):
            frames = dataset.frames_for(cid, lid)
            if not frames:
                raise DataError(f"{dataset.path}: no frame for camera {cid}, light {lid}")
            jobs.append(
                PairJob(v, l, [str(dataset.frame_path(f)) for f in frames], [f.exposure_s for f in frames],
                        calibration, cid, lid, gain_e_per_dn, read_noise_dn)
            )
    V, L = len(cams), len(lts)
    data = np.zeros((V, L, grid.rows, grid.cols, 3), dtype=np.float32)
    mask = np.zeros((V, L, grid.rows, grid.cols), dtype=np.uint8)
    workers = workers or os.cpu_count() or 1
    done = 0
    if workers == 1:
        results = map(process_pair, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver"))
        results = pool.map(process_pair, jobs, chunksize=max(1, len(jobs) // (8 * workers)))
    try:
        for v, l, vals, m in results:
            data[v, l] = vals
            mask[v, l] = m
            done += 1
            if progress:
                progress(done, len(jobs))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    view_dirs = np.stack([texel_directions(grid, calibration.camera(c).camera.centre)[0] for c in cams]).astype(np.float32)
    light_dirs = np.stack([texel_directions(grid, calibration.light(l).position)[0] for l in lts]).astype(np.float32)
    def nominal(points):
        th, ph = vector_to_spherical(np.asarray(points))
        return np.rad2deg(np.stack([th, ph], -1)).round(6).tolist()

    attrs = {
        "working_space": config.working_space,
        "cos_included": True,
        "pitch_m": grid.pitch,
        "view_ids": cams,
        "light_ids": lts,
        "view_theta_phi_deg": nominal([calibration.camera(c).camera.centre for c in cams]),
        "light_theta_phi_deg": nominal([calibration.light(l).position for l in lts]),
        "source": str(dataset.path),
        "session_id": dataset.session_id,
    }
    return write_cube(out_path, data, mask, view_dirs, light_dirs, attrs, tile=config.tile)
