"""Calibration results → the calibration and intrinsics files (:mod:`btfkit.store.calibration`)."""

from __future__ import annotations

import numpy as np

from ..geometry import SampleGrid
from ..store.calibration import Calibration, CameraCalibration, CameraIntrinsics, LightCalibration
from .extrinsics import DomeResult
from .intrinsics import IntrinsicsResult
from .lights import LightResult

__all__ = ["calibration_from_results", "intrinsics_record", "intrinsics_from_record", "nominal_lights"]

_FREE_NAMES = {"none": [], "k1": ["k1"], "k1k2": ["k1", "k2"], "k1k2p1p2": ["k1", "k2", "p1", "p2"],
               "k1k2p1p2k3": ["k1", "k2", "p1", "p2", "k3"]}


def calibration_from_results(
    dome: DomeResult,
    grid: SampleGrid,
    lights: dict[str, tuple[LightResult, np.ndarray]] | None = None,
    *,
    serials: dict[str, str] | None = None,
    radiometric: dict[str, np.ndarray] | None = None,
    source: str = "btfkit calibrate",
) -> Calibration:
    """A calibration file's content: every camera of ``dome`` with its
    statistics and covariance; ``lights``: {id: (result, intensity)}.
    Radiometric responses are not measured here: pass them (default ones)."""
    cams = []
    for cid, r in dome.cameras.items():
        names = ["fx", "fy", "cx", "cy", *_FREE_NAMES[r.model]] if r.covariance.shape[0] > 6 else []
        names += ["rx", "ry", "rz", "tx", "ty", "tz"]
        stats = {
            "model": r.model, "rms_px": r.rms_px, "sigma_px": r.sigma_px, "n_views": r.n_frames, "n_points": r.n_points,
            "projection_sigma_rms_px": r.projection_sigma_rms_px, "projection_sigma_max_px": r.projection_sigma_max_px,
            "centre_sigma_mm": r.centre_sigma_mm, "rotation_sigma_deg": r.rotation_sigma_deg,
        }
        rad = np.ones(3) if radiometric is None else np.asarray(radiometric[cid], float)
        cams.append(CameraCalibration(cid, (serials or {}).get(cid, ""), r.camera, rad, stats, names, r.covariance))
    lts = [LightCalibration(lid, lr.position, np.asarray(inten, float), lr.covariance) for lid, (lr, inten) in (lights or {}).items()]
    return Calibration(cams, lts, grid, source=source)


def nominal_lights(rig, prior_sigma_m: float = 0.01) -> dict[str, tuple[LightResult, np.ndarray]]:
    """The rig file's light positions as results, each with the covariance
    (prior_sigma_m)²·I of the dome geometry (what ``calibrate lights``
    refines)."""
    cov = np.eye(3) * float(prior_sigma_m) ** 2
    return {l.id: (LightResult(np.asarray(l.position, float), cov, float("nan"), 0), np.asarray(l.intensity, float))
            for l in rig.lights}


def intrinsics_record(res: IntrinsicsResult, camera_id: str) -> CameraIntrinsics:
    """One camera's entry of the intrinsics file."""
    stats = {"rms_px": res.rms_px, "sigma_px": res.sigma_px, "n_views": res.n_views, "n_points": res.n_points,
             "projection_sigma_rms_px": res.projection_sigma_rms_px, "projection_sigma_max_px": res.projection_sigma_max_px,
             "working_distance_m": res.working_distance}
    return CameraIntrinsics(camera_id, res.image_size[0], res.image_size[1], res.K, res.dist, res.model,
                            list(res.params), res.covariance, stats)


def intrinsics_from_record(rec: CameraIntrinsics) -> IntrinsicsResult:
    """An intrinsics file's entry as the result :func:`.extrinsics.calibrate_dome`
    takes (the board views themselves are not kept: no per-view poses)."""
    s = rec.stats
    return IntrinsicsResult(
        K=np.asarray(rec.K, float), dist=np.asarray(rec.dist, float), model=rec.model, image_size=(rec.width, rec.height),
        params=list(rec.params), covariance=np.asarray(rec.covariance, float), rms_px=float(s.get("rms_px", np.nan)),
        sigma_px=float(s.get("sigma_px", np.nan)), per_view_rms=np.zeros(0), n_points=int(s.get("n_points", 0)),
        rvecs=[], tvecs=[], working_distance=float(s.get("working_distance_m", np.nan)),
        projection_sigma_rms_px=float(s.get("projection_sigma_rms_px", np.nan)),
        projection_sigma_max_px=float(s.get("projection_sigma_max_px", np.nan)),
    )
