"""Radiometric calibration scenes on the simulated dome: flat fields and a white reference.

* **Flat fields** (:func:`photon_transfer_frames`): a diffuse source held
  over the lens (an integrating sphere's port, or an opal diffuser) gives
  the sensor a nearly uniform radiance, ``radiance`` per channel times a
  gentle fall-off 1 − 0.1·r² (r the distance from the image centre over the
  half-diagonal), exposed for each exposure time twice (a pair), and the
  same exposure times with the lens capped (dark pairs).  The frames are
  exposed by the camera's :class:`~.sensor.SensorModel`, so their noise is
  the sensor's physics: shot noise of light and dark current, read noise,
  quantisation.
* **White reference** (:func:`white_reference_frames`): a Lambertian
  target of directional-hemispherical reflectance ``albedo`` (per channel;
  BRDF albedo/π) put on the holder in place of the sample, lit by each
  light alone, seen by every camera, plus one frame per camera with every
  light off.  The lights emit what the dome's lights really emit
  (:attr:`.dome.SimDome.light_intensity`), not the rig's nominal values; a
  measured camera (``[sim] spectral_camera``) sees the white through its
  sensitivities under each light's spectrum
  (:meth:`.dome.SimDome.seen_light_intensity`).
  ``dead`` lights stay dark (they do not switch on), ``stuck`` lights are on
  in every frame (they do not switch off), and ``drift`` scales a light's
  output, for the check's tests.

Every frame is a DNG (bytes) and is reproducible: its noise is seeded from
(the dome's seed, ``seed``, the camera, what the frame shows, its index).
"""

from __future__ import annotations

import numpy as np

from ...reflectance import LafortuneParams
from .dng import dng_bytes
from .optics import SimScene, camera_footprint, render_radiance
from .sensor import expected_dn, expose

__all__ = ["photon_transfer_frames", "flat_radiance_for", "white_reference_frames", "WHITE_REFERENCE_ALBEDO"]

#: A sintered-PTFE white standard's reflectance (about 0.99 over the visible).
WHITE_REFERENCE_ALBEDO = (0.99, 0.99, 0.99)

_FLAT, _DARK, _WHITE, _OFF = 1, 2, 3, 4


def _rng(dome, seed, camera_id, kind, *codes):
    cam = list(dome.cameras).index(camera_id)
    return np.random.default_rng([dome.seed, 0x7AD1, int(seed), cam, kind, *[int(c) for c in codes]])


def _falloff(h: int, w: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return 1.0 - 0.1 * r2


def flat_radiance_for(dome, camera_id: str, longest_exposure_s: float, fraction: float = 0.9,
                      colour=(0.8, 1.0, 0.6)) -> np.ndarray:
    """Flat-field radiance (3,) of relative ``colour`` whose brightest channel
    reaches ``fraction`` of the sensor's range at the image centre after
    ``longest_exposure_s`` (dark current included)."""
    s = dome.sensor(camera_id)
    c = np.asarray(colour, dtype=np.float64)
    full_e = fraction * (s.white_level - s.black_level) * s.gain_e_per_dn - s.dark_current_e_per_s * longest_exposure_s
    per_unit = np.asarray(s.sensitivity) * c * longest_exposure_s  # electrons per unit radiance scale
    return c * (full_e / per_unit.max())


def photon_transfer_frames(dome, camera_id: str, exposures_s, *, radiance=None, seed: int = 0) -> dict:
    """{"flat": [(a, b, t)], "dark": [(a, b, t)]} DNG pairs of ``camera_id``,
    one flat and one dark pair per exposure time (seconds)."""
    exposures = [float(t) for t in exposures_s]
    s = dome.sensor(camera_id)
    if radiance is None:
        radiance = flat_radiance_for(dome, camera_id, max(exposures))
    field = _falloff(s.height, s.width)[..., None] * np.asarray(radiance, dtype=np.float64)[None, None, :]
    dark = np.zeros_like(field)
    out = {"flat": [], "dark": []}
    for kind, name, scene in ((_FLAT, "flat", field), (_DARK, "dark", dark)):
        for i, t in enumerate(exposures):
            pair = []
            for k in range(2):
                mosaic = expose(scene, t, s, _rng(dome, seed, camera_id, kind, i, k))
                pair.append(dng_bytes(mosaic, s, exposure_s=t, iso=100, model="SimCam",
                                      serial=dome.serials[camera_id]))
            out[name].append((pair[0], pair[1], t))
    return out


def _white_scene(dome, albedo) -> SimScene:
    g = dome.grid
    a = np.asarray(albedo, dtype=np.float32).reshape(3)
    k = dome.material.n_lobes
    shape = (g.rows, g.cols)
    white = LafortuneParams(
        np.broadcast_to(a / np.float32(np.pi), shape + (3,)).copy(),
        np.zeros(shape + (3,), np.float32),
        np.zeros(shape + (k, 3), np.float32),
        np.ones(shape + (k,), np.float32),
    )
    return SimScene(g, white, dome.markers)


def _white_radiance(dome, scene, footprints, camera_id, light_id, intensity):
    """Camera-channel radiance of the target; a measured camera sees the
    (spectrally flat) white through its sensitivities under the light's spectrum."""
    if camera_id not in footprints:  # the target is uniform: one ray per pixel is enough
        footprints[camera_id] = camera_footprint(scene, dome.cameras[camera_id], supersample=1)
    pos = np.asarray(dome.lights[light_id].position, dtype=np.float64)
    if dome.spectral is None:
        return render_radiance(scene, footprints[camera_id], pos, intensity)
    return dome.camera_radiance(render_radiance(scene, footprints[camera_id], pos, np.ones(3)), intensity)


def _exposure_for(dome, camera_id, radiances, fraction=0.5) -> float:
    """The exposure that puts the brightest pixel of any of ``radiances`` at ``fraction`` of the range."""
    s = dome.sensor(camera_id)
    peak = max((float(r.max()) for r in radiances), default=0.0)
    if peak <= 0:
        return 0.01
    return fraction * (s.white_level - s.black_level) * s.gain_e_per_dn / (peak * max(s.sensitivity))


def white_reference_frames(dome, light_ids=None, camera_ids=None, *, albedo=WHITE_REFERENCE_ALBEDO, seed: int = 0,
                           dead=(), stuck=(), drift=None, progress=None) -> dict:
    """{"exposure_s": {camera: t}, "off": {camera: DNG}, "lights": {light: {camera: DNG}}}: the
    white reference under each light alone (and with all lights off), one
    exposure per camera that puts its brightest light at half the range.
    ``progress(done, total)`` is called after each frame."""
    lights = list(dome.lights) if light_ids is None else list(light_ids)
    cameras = list(dome.cameras) if camera_ids is None else list(camera_ids)
    drift = dict(drift or {})
    scene, footprints = _white_scene(dome, albedo), {}
    out = {"exposure_s": {}, "off": {}, "lights": {lid: {} for lid in lights}}
    total, done = len(cameras) * (len(lights) + 1), 0
    for cid in cameras:
        s = dome.sensor(cid)

        def shown(lid):
            return dome.light_intensity[lid] * float(drift.get(lid, 1.0))

        rad = {lid: _white_radiance(dome, scene, footprints, cid, lid, shown(lid)) for lid in set(lights) | set(stuck)}
        always = sum((rad[lid] for lid in stuck), np.zeros_like(next(iter(rad.values()))))
        t = _exposure_for(dome, cid, [rad[lid] + always for lid in lights])
        out["exposure_s"][cid] = t
        frames = [(_OFF, None, always)] + [(_WHITE, lid, always + (0 if lid in dead or lid in stuck else rad[lid]))
                                          for lid in lights]
        for kind, lid, radiance in frames:
            code = 0 if lid is None else list(dome.lights).index(lid) + 1
            mosaic = expose(radiance, t, s, _rng(dome, seed, cid, kind, code))
            cm, neutral = dome.dng_colour()
            dng = dng_bytes(mosaic, s, exposure_s=t, iso=100, model="SimCam", serial=dome.serials[cid],
                            colour_matrix=cm, as_shot_neutral=neutral)
            if lid is None:
                out["off"][cid] = dng
            else:
                out["lights"][lid][cid] = dng
            done += 1
            if progress is not None:
                progress(done, total)
    return out


def white_reference_truth(dome, camera_id: str, light_id: str, albedo=WHITE_REFERENCE_ALBEDO) -> np.ndarray:
    """Noise-free DN above black per second of the white reference under ``light_id`` (for tests)."""
    scene = _white_scene(dome, albedo)
    rad = _white_radiance(dome, scene, {}, camera_id, light_id, dome.light_intensity[light_id])
    s = dome.sensor(camera_id)
    return (expected_dn(rad, 1.0, s) - s.black_level - s.dark_current_e_per_s / s.gain_e_per_dn)
