"""The simulated dome: the embedded rig's cameras and lights, rendered.

``SimDome`` holds the ground truth (material, markers, exact camera models,
light positions, sensor) and answers captures: the camera renders the
radiance the sample sends it under the light that is on, exposes its Bayer
sensor with noise and returns a DNG.  Every frame is reproducible: its noise
is seeded from (seed, camera, light, exposure, how many frames that camera
took with that light and exposure).

With the rig's ``[sim] spectral_camera`` the camera is a measured one
(:mod:`.spectral`): the RGB scene, rendered under a white light, is taken
to spectra by the Mallett–Yuksel basis and seen through the camera's
sensitivities under the light's LED spectrum (:func:`.spectral.rgb_camera_tensor`),
and the DNG carries that camera's D65 ColorMatrix and raw white.  Unset, the
camera is an ideal linear Rec.709 one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ...config import RigConfig
from ...errors import DeviceError
from ...geometry import PinholeCamera, SampleGrid, look_at
from ...store.calibration import Calibration, CameraCalibration, LightCalibration
from ..camera_link import Shot
from .dng import dng_bytes
from .markers import default_marker_layout
from .material import default_material
from .optics import CameraFootprint, SimScene, camera_footprint, render_radiance
from .sensor import SensorModel, expose
from .spectral import SpectralCamera, camera_radiance, dng_colour, rgb_camera_tensor

__all__ = ["SimDome", "SimCamera", "SimLights", "camera_from_config", "true_light_intensities"]


def camera_from_config(cfg) -> PinholeCamera:
    """The pinhole camera a rig entry describes (its priors taken as exact)."""
    intr = cfg.intrinsics
    cx = intr.cx if intr.cx is not None else (intr.width - 1) / 2.0
    cy = intr.cy if intr.cy is not None else (intr.height - 1) / 2.0
    K = np.array([[intr.focal_px, 0.0, cx], [0.0, intr.focal_px, cy], [0.0, 0.0, 1.0]])
    R, t = look_at(cfg.pose.position, cfg.pose.look_at, cfg.pose.up)
    return PinholeCamera(K, np.asarray(intr.dist, dtype=float), R, t, intr.width, intr.height, name=cfg.id)


def true_light_intensities(lights, intensity_spread: float, colour_spread: float, seed: int) -> dict:
    """{light id: RGB intensity (3,)} the simulated lights really emit.

    Each light's nominal intensity times a brightness factor 1 + N(0,
    ``intensity_spread``²) and per-channel colour factors 1 + N(0,
    ``colour_spread``²) normalised to mean 1 (so the colour does not change
    the brightness), each factor clipped at 0.2; drawn from a generator
    seeded with (seed, light index), so that the same rig and seed give the
    same lights.  Both spreads 0: the nominal intensities exactly.
    """
    out = {}
    for i, l in enumerate(lights):
        nominal = np.asarray(l.intensity, dtype=float)
        if not (intensity_spread or colour_spread):
            out[l.id] = nominal
            continue
        rng = np.random.default_rng([int(seed), 0x11647, i])
        brightness = max(0.2, 1.0 + intensity_spread * rng.standard_normal())
        tint = np.maximum(0.2, 1.0 + colour_spread * rng.standard_normal(3))
        out[l.id] = nominal * brightness * tint / tint.mean()
    return out


class SimDome:
    """Ground truth and state of the simulated dome for a rig config."""

    def __init__(self, rig: RigConfig, seed: int | None = None):
        self.rig = rig
        sim = rig.sim
        if sim is None:
            from ...config import SimConfig

            sim = SimConfig()
        self.seed = sim.seed if seed is None else int(seed)
        self.supersample = sim.supersample
        s = rig.sample
        self.grid = SampleGrid(s.rows, s.cols, s.pitch_m)
        self.material, self.regions = default_material(self.grid, seed=self.seed)
        self.markers = default_marker_layout(self.grid, dictionary=s.marker_dictionary)
        self.scene = SimScene(self.grid, self.material, self.markers)
        self.cameras = {c.id: camera_from_config(c) for c in rig.cameras}
        self.serials = {c.id: c.serial for c in rig.cameras}
        self.sensor_cfg = sim.sensor
        self.lights = {l.id: l for l in rig.lights}
        self.light_intensity = true_light_intensities(rig.lights, sim.light_intensity_spread,
                                                      sim.light_colour_spread, self.seed)
        # a measured camera (rig [sim] spectral_camera) sees the RGB scene through its spectra
        self.spectral = SpectralCamera(sim.spectral_camera) if sim.spectral_camera else None
        self._tensor = rgb_camera_tensor(self.spectral) if self.spectral else None
        self._footprints: dict[str, CameraFootprint] = {}
        self._radiance: dict[tuple[str, str], np.ndarray] = {}
        self._counts: dict[tuple, int] = {}
        self.light_on: str | None = None
        # What is lit: {light id: fraction of full power}.  By default the one
        # ``light_on``; a simulated light controller on a pty replaces it.
        self.light_state: Callable[[], dict[str, float]] = lambda: {} if self.light_on is None else {self.light_on: 1.0}

    # -- ground truth ------------------------------------------------------
    def reference_board_images(self, board, camera_ids=None, *, seed: int | None = None,
                               blur_sigma_px: float = 0.7) -> dict:
        """{camera: 8-bit image} of the calibration board in its reference
        placement (:func:`.calibration_scenes.reference_board_images`)."""
        from .calibration_scenes import reference_board_images

        return reference_board_images(self, board, camera_ids, seed=seed, blur_sigma_px=blur_sigma_px)

    def sensor(self, camera_id: str) -> SensorModel:
        cam = self.cameras[camera_id]
        sc = self.sensor_cfg
        return SensorModel(
            width=cam.width,
            height=cam.height,
            black_level=sc.black_level,
            white_level=sc.white_level,
            gain_e_per_dn=sc.gain_e_per_dn,
            read_noise_e=sc.read_noise_e,
            dark_current_e_per_s=sc.dark_current_e_per_s,
            sensitivity=np.asarray(sc.sensitivity, dtype=float),
        )

    def radiometric(self, camera_id: str) -> np.ndarray:
        """DN above black per second per unit radiance (what calibration measures)."""
        return np.asarray(self.sensor_cfg.sensitivity, dtype=float) / self.sensor_cfg.gain_e_per_dn

    def true_calibration(self) -> Calibration:
        return Calibration(
            cameras=[CameraCalibration(cid, self.serials[cid], cam, self.radiometric(cid)) for cid, cam in self.cameras.items()],
            lights=[LightCalibration(l.id, np.asarray(l.position, float), self.light_intensity[l.id].copy())
                    for l in self.lights.values()],
            grid=self.grid,
            source="simulator ground truth",
        )

    def seen_light_intensity(self, light_id: str) -> np.ndarray:
        """(3,) what the cameras' channels see of light ``light_id`` on a
        spectrally flat white: its RGB intensity for the ideal camera; for a
        measured one (``[sim] spectral_camera``) the camera's response to the
        light's spectrum (on the scale of :meth:`radiometric`).  What a
        white-reference radiometry measures."""
        return np.asarray(self.camera_radiance(np.ones(3), self.light_intensity[light_id]), dtype=np.float64)

    def camera_radiance(self, rgb_per_unit_light, intensity) -> np.ndarray:
        """Camera-channel radiance (..., 3) of a scene rendered in RGB under a
        white light of unit intensity, lit by a light of RGB ``intensity``."""
        if self.spectral is None:
            return np.asarray(rgb_per_unit_light) * np.asarray(intensity, dtype=np.float64)
        return camera_radiance(rgb_per_unit_light, intensity, self._tensor)

    def dng_colour(self):
        """(ColorMatrix1, AsShotNeutral) the cameras' DNGs carry (None, None: the ideal camera's identity)."""
        return dng_colour(self.spectral) if self.spectral else (None, None)

    # -- rendering ---------------------------------------------------------
    def footprint(self, camera_id: str) -> CameraFootprint:
        if camera_id not in self._footprints:
            self._footprints[camera_id] = camera_footprint(self.scene, self.cameras[camera_id], supersample=self.supersample)
        return self._footprints[camera_id]

    def radiance(self, camera_id: str, light_id: str | None) -> np.ndarray:
        cam = self.cameras[camera_id]
        if light_id is None:
            return np.zeros((cam.height, cam.width, 3), dtype=np.float32)
        key = (camera_id, light_id)
        if key not in self._radiance:
            l = self.lights[light_id]
            intensity = self.light_intensity[light_id]
            rad = render_radiance(self.scene, self.footprint(camera_id), np.asarray(l.position, float),
                                  intensity if self.spectral is None else np.ones(3))
            self._radiance[key] = rad if self.spectral is None else camera_radiance(rad, intensity, self._tensor)
        return self._radiance[key]

    def capture_dng(self, camera_id: str, exposure_s: float, iso: int = 100) -> bytes:
        """Render, expose and encode one frame of ``camera_id`` under the lights that are on.

        Radiance is linear in the sources, so several lights at partial
        levels add up as ``Σ level · radiance(light)``.
        """
        if camera_id not in self.cameras:
            raise DeviceError(f"simulated dome has no camera {camera_id!r}")
        lit = {lid: float(level) for lid, level in sorted(self.light_state().items()) if level > 0}
        key = (camera_id, tuple(lit.items()), round(float(exposure_s), 12))
        count = self._counts.get(key, 0)
        self._counts[key] = count + 1
        cam_index = list(self.cameras).index(camera_id)
        light_codes = [list(self.lights).index(lid) + 1 for lid in lit] or [0]
        level_codes = [int(round(level * 1000)) for level in lit.values() if level != 1.0]
        t_code = int(round(float(exposure_s) * 1e9))
        rng = np.random.default_rng([self.seed, cam_index, *light_codes, t_code, count, *level_codes])
        if lit:
            radiance = sum(level * self.radiance(camera_id, lid) for lid, level in lit.items())
        else:
            radiance = self.radiance(camera_id, None)
        sensor = self.sensor(camera_id)
        mosaic = expose(radiance, exposure_s, sensor, rng)
        cm, neutral = self.dng_colour()
        return dng_bytes(mosaic, sensor, exposure_s=exposure_s, iso=iso, model="SimCam", serial=self.serials[camera_id],
                         colour_matrix=cm, as_shot_neutral=neutral)


@dataclass
class SimCamera:
    """A camera link straight into the simulator (no wire)."""

    dome: SimDome
    id: str

    @property
    def serial(self) -> str:
        return self.dome.serials[self.id]

    def capture(self, exposure_s: float, iso: int) -> Shot:
        return Shot(self.dome.capture_dng(self.id, exposure_s, iso), float(exposure_s), int(iso))


@dataclass
class SimLights:
    dome: SimDome

    def set_light(self, light_id: str | None) -> None:
        if light_id is not None and light_id not in self.dome.lights:
            raise DeviceError(f"simulated light controller has no light {light_id!r}")
        self.dome.light_on = light_id
