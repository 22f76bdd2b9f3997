"""A colour chart on the holder, rendered spectrally: what a camera with
measured spectral sensitivities records of it under one of the dome's lights.

Physics, wavelength by wavelength on the chart data's grid (380–730 nm in
10 nm steps, :data:`SPECTRAL_SHAPE`): a Lambertian patch of spectral
reflectance ρ(λ) lit by a point light of spectral intensity I(λ) at distance
d and incidence θ_i sends the spectral radiance

    L(λ) = ρ(λ)/π · I(λ) · cos θ_i / d²

towards the camera (Pharr, Jakob & Humphreys, "Physically Based Rendering",
4th ed., §4.3 and §12.1, per wavelength), and a pixel behind the colour
filter of channel c collects

    μ_e = t · s_c · k · Σ_λ L(λ) S_c(λ) Δλ       electrons,

S_c the camera's measured relative spectral sensitivity (colour-science's
``MSDS_CAMERA_SENSITIVITIES``, by default the Nikon D5100 measured by NPL),
s_c the sensor's ``sensitivity`` (e⁻/s per unit radiance, see :mod:`.sensor`)
and k = 1 / Σ_λ I₀(λ) S_G(λ) Δλ, which makes the green channel's response to
a white surface under a unit light the same as the RGB simulator's.  The
sensor then adds photon (Poisson) and read noise and quantises
(:func:`.sensor.expose`).  Nothing here uses a colour matrix: the camera's
raw RGB comes out of the spectra, and its relation to the chart's reference
colours is whatever the sensitivities make it.

Light spectra: every light is a white LED of the spectrum ``base``
(default CIE 15:2018 LED-B3, a phosphor-converted blue LED of 4103 K),
tinted by the light's RGB ``intensity`` (I_R, I_G, I_B) through the
Mallett & Yuksel (2019) sRGB basis spectra B_c(λ), which add up to 1 at
every wavelength:

    I(λ) = I₀(λ) · Σ_c I_c B_c(λ)

so a light of equal RGB intensities has the base spectrum scaled by I.

Reflectances: the chart's 24 patches are colour-science's
``SDS_COLOURCHECKERS["BabelColor Average"]`` (Pascale 2006), whose D50
colorimetry is ``CCS_COLOURCHECKERS["BabelColor Average"]``, the reference
the calibration scores against.  The card around the patches is black
(0.04) with white (0.8) around the markers, all spectrally flat; the holder
around the card is :mod:`.markers`' grey plate with its own ring of markers.

The dome's own frames go through the same camera when the rig sets
``[sim] spectral_camera`` (:func:`rgb_camera_tensor`: the RGB scene's
reflectances taken to spectra by the same basis); the chart is always
rendered through a measured camera, the dome's or by default the D5100.

The chart lies flat on the holder (z = 0), centred on the sample's centre,
its rows along +x, read upright from above when "up" is +y
(:mod:`btfkit.geometry.colour_chart`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import colour
import numpy as np

from ...geometry import PinholeCamera
from ...geometry.colour_chart import CHART_COLS, CHART_ROWS, ColourChartLayout
from .board import _subpixel_rays
from .markers import MarkerLayout, marker_albedo, marker_cells
from .sensor import SensorModel, expose

__all__ = [
    "SPECTRAL_SHAPE", "CHART_REFLECTANCES", "CAMERA_SENSITIVITIES", "LIGHT_SPECTRUM", "CARD_BLACK", "CARD_WHITE",
    "SpectralCamera", "ChartScene", "chart_reflectances", "light_spectrum", "patch_responses",
    "render_chart", "xyz_to_camera_matrix", "chart_exposure_s", "expose_chart", "SIM_CHART_PITCH_M", "ChartShot",
    "chart_shots", "rgb_camera_tensor", "camera_radiance", "dng_colour",
]

SPECTRAL_SHAPE = colour.SpectralShape(380, 730, 10)
CHART_REFLECTANCES = "BabelColor Average"
CAMERA_SENSITIVITIES = "Nikon 5100 (NPL)"
LIGHT_SPECTRUM = "LED-B3"
CARD_BLACK = 0.04
CARD_WHITE = 0.8
#: White card beyond the markers and the patch area's black frame (pitch units).
_CARD_MARGIN = 0.3
_FRAME = 0.1
_BLOCK_ROWS = 32


def _aligned(sd) -> np.ndarray:
    return np.asarray(sd.copy().align(SPECTRAL_SHAPE).values, dtype=np.float64)


def chart_reflectances(name: str = CHART_REFLECTANCES) -> np.ndarray:
    """(24, n) spectral reflectances of the chart's patches, row-major."""
    sds = colour.SDS_COLOURCHECKERS[name]
    return np.array([_aligned(sd) for sd in sds.values()])


def light_spectrum(intensity=(1.0, 1.0, 1.0), base: str = LIGHT_SPECTRUM) -> np.ndarray:
    """(n,) spectral intensity of a light of RGB ``intensity`` (module
    docstring); the base spectrum is scaled to unit luminance (Σ I₀ ȳ Δλ = 1)."""
    i = np.asarray(intensity, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(i)) or np.any(i < 0):
        raise ValueError(f"light intensity must be finite and ≥ 0, got {i.tolist()}")
    i0 = _aligned(colour.SDS_ILLUMINANTS[base])
    ybar = _aligned(colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"])[:, 1]
    i0 = i0 / (i0 @ ybar * SPECTRAL_SHAPE.interval)
    basis = _aligned(colour.recovery.MSDS_BASIS_FUNCTIONS_sRGB_MALLETT2019)
    return i0 * (basis @ i)


@dataclass(frozen=True)
class SpectralCamera:
    """Relative spectral sensitivities (n, 3) of a camera, scaled by k
    (module docstring) for the ``base`` light spectrum."""

    name: str = CAMERA_SENSITIVITIES
    base: str = LIGHT_SPECTRUM
    sensitivities: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        s = _aligned(colour.MSDS_CAMERA_SENSITIVITIES[self.name])
        k = 1.0 / (light_spectrum((1, 1, 1), self.base) @ s[:, 1] * SPECTRAL_SHAPE.interval)
        object.__setattr__(self, "sensitivities", s * k)

    def response(self, spectral_radiance) -> np.ndarray:
        """Camera-channel radiance (..., 3) of spectral radiances (..., n)."""
        return np.asarray(spectral_radiance, dtype=np.float64) @ self.sensitivities * SPECTRAL_SHAPE.interval


def rgb_camera_tensor(camera: SpectralCamera) -> np.ndarray:
    """W (3, 3, 3): W[c, k, j] = k·Σ_λ B_c(λ) B_k(λ) I₀(λ) S_j(λ) Δλ, so
    that a surface of RGB reflectance ρ (upsampled to ρ(λ) = Σ_c ρ_c B_c(λ)
    by the Mallett–Yuksel basis) under a light of RGB intensity I (its
    spectrum Σ_k I_k B_k(λ)·I₀(λ), :func:`light_spectrum`) gives camera
    channel j the response Σ_c Σ_k ρ_c I_k W[c, k, j]."""
    basis = _aligned(colour.recovery.MSDS_BASIS_FUNCTIONS_sRGB_MALLETT2019)
    i0 = light_spectrum((1.0, 1.0, 1.0), camera.base) / basis.sum(axis=1)
    return np.einsum("lc,lk,l,lj->ckj", basis, basis, i0, camera.sensitivities) * SPECTRAL_SHAPE.interval


def camera_radiance(rgb_per_unit_light, intensity, tensor) -> np.ndarray:
    """Camera-channel radiance (..., 3) of a scene rendered in RGB under a
    light of unit intensity (``rgb_per_unit_light`` (..., 3): f_c·cos θ_i/d²
    per channel) when the light's RGB intensity is ``intensity``
    (:func:`rgb_camera_tensor`)."""
    rgb = np.asarray(rgb_per_unit_light, dtype=np.float32)
    m = np.einsum("k,ckj->cj", np.asarray(intensity, dtype=np.float64), tensor).astype(np.float32)
    return rgb @ m


def dng_colour(camera: SpectralCamera) -> tuple[np.ndarray, np.ndarray]:
    """(ColorMatrix1, AsShotNeutral) the camera's DNG states: the maker's
    D65 matrix (:func:`xyz_to_camera_matrix`) and its raw white under the
    untinted light."""
    white = camera.response(light_spectrum((1.0, 1.0, 1.0), camera.base))
    return xyz_to_camera_matrix(camera), white / white.max()


def patch_responses(camera: SpectralCamera, light, reflectances=None) -> np.ndarray:
    """(24, 3) camera response k·Σ ρ I S_c Δλ to each patch per unit
    cos θ_i/(π d²): the noise-free raw colour of the chart, the ground truth
    the calibration's patch sampling is tested against.  ``light``: (n,)
    spectral intensity (:func:`light_spectrum`)."""
    rho = chart_reflectances() if reflectances is None else np.asarray(reflectances, dtype=np.float64)
    return camera.response(rho * np.asarray(light, dtype=np.float64)[None, :])


def xyz_to_camera_matrix(camera: SpectralCamera, light=None) -> np.ndarray:
    """A maker's ColorMatrix1 for the camera's DNG (CalibrationIlluminant1
    D65): the 3×3 M (XYZ → camera) that best maps the CIE 1931 colour
    matching functions onto the camera's sensitivities, weighted by the
    illuminant (least squares over wavelength; ``light`` (n,), default CIE
    D65), scaled so that its white XYZ (Y = 1) maps to a camera white whose
    largest channel is 1.  It is the usual estimate from spectral data, made
    for daylight as the tag says, not for the dome's lights and not a fit
    to the chart."""
    cmfs = _aligned(colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"])
    if light is None:
        light = _aligned(colour.SDS_ILLUMINANTS["D65"])
    w = np.asarray(light, dtype=np.float64)[:, None]
    m, *_ = np.linalg.lstsq(cmfs * w, camera.sensitivities * w, rcond=None)
    M = m.T
    white = cmfs.T @ light
    return M / (M @ (white / white[1])).max()


@dataclass(frozen=True)
class ChartScene:
    """The chart on the holder: layout, printed patch pitch (metres), the
    patches' reflectances (24, n) and the holder's markers around it."""

    layout: ColourChartLayout
    pitch_m: float
    holder: MarkerLayout
    reflectances: np.ndarray = field(default_factory=chart_reflectances, repr=False, compare=False)

    def card_half_extent_m(self) -> tuple[float, float]:
        hx, hy = self.layout.extent()
        return (hx + _CARD_MARGIN) * self.pitch_m, (hy + _CARD_MARGIN) * self.pitch_m


def _surface(scene: ChartScene, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(patch index or −1, flat albedo) at sample-frame points (x, y)."""
    lay = scene.layout
    u, v = x / scene.pitch_m, y / scene.pitch_m  # chart frame, pitch units
    hx, hy = scene.card_half_extent_m()
    albedo = np.where((np.abs(x) <= hx) & (np.abs(y) <= hy), CARD_WHITE, marker_albedo(scene.holder, x, y))
    frame = (np.abs(u) <= CHART_COLS / 2 + _FRAME) & (np.abs(v) <= CHART_ROWS / 2 + _FRAME)
    albedo = np.where(frame, CARD_BLACK, albedo)
    col = np.floor(u + CHART_COLS / 2).astype(np.intp)
    row = np.floor(CHART_ROWS / 2 - v).astype(np.intp)
    cu, cv = u - (col - (CHART_COLS - 1) / 2), v - ((CHART_ROWS - 1) / 2 - row)
    inside = (col >= 0) & (col < CHART_COLS) & (row >= 0) & (row < CHART_ROWS)
    inside &= (np.abs(cu) <= lay.patch / 2) & (np.abs(cv) <= lay.patch / 2)
    patch = np.where(inside, row * CHART_COLS + col, -1)
    for mid, c in zip(lay.marker_ids, lay.marker_corners()):
        cells = marker_cells(lay.dictionary, mid)
        n = cells.shape[0]
        mu, mv = (u - c[0, 0]) / lay.marker, (c[0, 1] - v) / lay.marker
        on = (mu >= 0) & (mu < 1) & (mv >= 0) & (mv < 1)
        cu_ = np.clip(np.floor(mu * n).astype(np.intp), 0, n - 1)
        cv_ = np.clip(np.floor(mv * n).astype(np.intp), 0, n - 1)
        albedo = np.where(on, np.where(cells[cv_, cu_], CARD_WHITE, CARD_BLACK), albedo)
    return patch, np.where(patch >= 0, 0.0, albedo)


def render_chart(scene: ChartScene, camera: PinholeCamera, spectral: SpectralCamera, light_position, light,
                 supersample: int = 3) -> np.ndarray:
    """Camera-channel radiance (H, W, 3) float32 of the chart scene seen by
    ``camera`` under a point light at ``light_position`` of spectral
    intensity ``light`` (n,): the mean over S×S sub-pixel rays (as in
    :mod:`.optics`) of the module docstring's L(λ) through the camera's
    sensitivities."""
    s = int(supersample)
    lp = np.asarray(light_position, dtype=np.float64).reshape(3)
    patch_rgb = patch_responses(spectral, light, scene.reflectances)
    flat_rgb = spectral.response(np.asarray(light, dtype=np.float64))  # per unit flat albedo
    w, h = int(camera.width), int(camera.height)
    acc = np.zeros((h * w, 3))
    c = camera.centre
    if c[2] <= 0:
        return acc.reshape(h, w, 3).astype(np.float32)
    for y0 in range(0, h, _BLOCK_ROWS):
        y1 = min(h, y0 + _BLOCK_ROWS)
        d = _subpixel_rays(camera, y0, y1, s)
        pixel = y0 * w + np.arange((y1 - y0) * w).repeat(s * s)
        ok = d[:, 2] < 0
        t = -c[2] / np.where(ok, d[:, 2], -1.0)
        pts = c + t[:, None] * d
        patch, albedo = _surface(scene, pts[:, 0], pts[:, 1])
        rgb = np.where((patch >= 0)[:, None], patch_rgb[np.maximum(patch, 0)], albedo[:, None] * flat_rgb[None])
        v = lp - pts
        d2 = np.einsum("ij,ij->i", v, v)
        shade = np.maximum(v[:, 2], 0.0) / np.sqrt(d2) / d2 / np.pi
        rgb *= (shade * ok)[:, None]
        for ch in range(3):
            acc[:, ch] += np.bincount(pixel, weights=rgb[:, ch], minlength=h * w)
    return (acc / s**2).reshape(h, w, 3).astype(np.float32)


def chart_exposure_s(radiance, sensor: SensorModel, level: float = 0.6) -> float:
    """The exposure that puts the brightest photosite's mean at ``level`` of
    the range above black: what a technician sets from a test frame."""
    peak = float((sensor.mosaic(radiance) * np.asarray(sensor.sensitivity)[sensor.channel_map()]).max())
    if not peak > 0:
        raise ValueError("the chart is not lit in this view")
    return level * (sensor.white_level - sensor.black_level) * sensor.gain_e_per_dn / peak


def expose_chart(radiance, sensor: SensorModel, exposure_s: float, seed) -> np.ndarray:
    """One raw frame of the chart radiance (photon and read noise, ADC)."""
    return expose(radiance, exposure_s, sensor, np.random.default_rng(seed))


#: Printed patch pitch of the chart the simulated dome is calibrated with:
#: a 6 mm pitch puts the card (56 × 28 mm) inside every camera's view.
SIM_CHART_PITCH_M = 0.006


@dataclass
class ChartShot:
    """One simulated chart frame: the DNG, its exposure, and the ground
    truth (the noise-free raw colour of each patch, :func:`patch_responses`)."""

    camera_id: str
    light_id: str
    dng: bytes
    exposure_s: float
    patch_truth: np.ndarray


def chart_shots(dome, light_id: str, camera_ids=None, *, layout: ColourChartLayout | None = None,
                pitch_m: float = SIM_CHART_PITCH_M, centre=(0.0, 0.0), spectral: SpectralCamera | None = None,
                exposure_s: float | None = None, seed: int | None = None,
                supersample: int | None = None) -> dict[str, ChartShot]:
    """{camera: :class:`ChartShot`} of the chart on the dome's holder under
    light ``light_id`` alone.  ``centre`` (metres) shifts the chart on the
    holder (off-centre placements, a chart partly out of frame);
    ``exposure_s`` None: each camera's :func:`chart_exposure_s`; camera k's
    noise is seeded by (seed (default the dome's), k, light); ``supersample``
    defaults to the dome's."""
    from .dng import dng_bytes

    layout = layout or ColourChartLayout()
    spectral = spectral or dome.spectral or SpectralCamera()  # the dome's measured camera, else the default one
    scene = ChartScene(layout, float(pitch_m), dome.markers)
    lt = dome.lights[light_id]
    light = light_spectrum(dome.light_intensity[light_id], spectral.base)  # what the light really emits
    ids = list(dome.cameras) if camera_ids is None else list(camera_ids)
    base = dome.seed if seed is None else int(seed)
    offset = np.array([centre[0], centre[1], 0.0])
    cm = xyz_to_camera_matrix(spectral)
    white = spectral.response(light)
    out = {}
    for cid in ids:
        cam = dome.cameras[cid]
        # shifting the chart by o is the same as shifting camera and light by −o
        moved = PinholeCamera(cam.K, cam.dist, cam.R, cam.t + cam.R @ offset, cam.width, cam.height, name=cid)
        radiance = render_chart(scene, moved, spectral, np.asarray(lt.position, float) - offset, light,
                                supersample=dome.supersample if supersample is None else supersample)
        sensor = dome.sensor(cid)
        t = chart_exposure_s(radiance, sensor) if exposure_s is None else float(exposure_s)
        k = list(dome.cameras).index(cid)
        raw = expose_chart(radiance, sensor, t, [base, k, list(dome.lights).index(light_id), 0xC010])
        dng = dng_bytes(raw, sensor, exposure_s=t, iso=100, model="SimCam", serial=dome.serials[cid],
                        colour_matrix=cm, as_shot_neutral=white / white.max())
        out[cid] = ChartShot(cid, light_id, dng, t, patch_responses(spectral, light, scene.reflectances))
    return out
