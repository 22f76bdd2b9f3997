"""The simulated camera sensor: Bayer mosaic, photon and read noise, ADC.

Model (the linear photon-transfer model of EMVA Standard 1288, Release 4.0
Linear, chapter 2: signal and noise model): a pixel behind a colour filter of channel c that sees
radiance L for an exposure of t seconds collects on average

    μ_e = (L · s_c + μ_I) · t   electrons (s_c: ``sensitivity``, e⁻/s per unit radiance;
                                μ_I: ``dark_current_e_per_s``, thermal electrons per second),

the collected count is Poisson distributed (shot noise of the light and of
the dark current alike, EMVA 1288 §2.2 and §3.1), the readout adds
Gaussian noise of σ_r electrons, and the ADC gives

    DN = clip(round(black + e / K), 0, white),     K = ``gain_e_per_dn`` (e⁻/DN).

Above black and below saturation the output therefore has mean μ_e/K and
variance μ_e/K² + σ_r²/K² + 1/12 (the last term is the rounding's uniform
quantisation noise).  Saturation is the clip at the white level.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SensorModel", "CFA_CHANNELS", "cfa_indices", "mosaic", "expose", "expected_dn"]

#: Channel index of each CFA letter (linear RGB, 0 = R, 1 = G, 2 = B).
CFA_CHANNELS = {"R": 0, "G": 1, "B": 2}


def cfa_indices(pattern: str) -> np.ndarray:
    """2×2 array of channel indices for a Bayer pattern string read row by row,
    e.g. "RGGB" → [[0, 1], [1, 2]]."""
    p = pattern.upper()
    if sorted(p) != ["B", "G", "G", "R"]:
        raise ValueError(f"a Bayer pattern has one R, two G and one B, got {pattern!r}")
    return np.array([CFA_CHANNELS[ch] for ch in p], dtype=np.intp).reshape(2, 2)


@dataclass(frozen=True)
class SensorModel:
    """A Bayer sensor with a linear response, shot and read noise and a 14-bit ADC.

    The default ``sensitivity`` puts a matte texel (ρ_d ≈ 0.1 sr⁻¹ at θ_i = 45°)
    lit by a unit-intensity light at 0.5 m (normal irradiance 4, radiance ≈ 0.28)
    at ≈ 7500 DN above black for a 10 ms exposure: mid-range of the 14-bit scale.
    The channels are equal so that a neutral surface gives equal raw values,
    which keeps the DNG's colour processing the identity (see :mod:`.dng`).
    """

    width: int = 640
    height: int = 480
    pattern: str = "RGGB"
    black_level: int = 512
    white_level: int = 16383
    gain_e_per_dn: float = 1.5
    read_noise_e: float = 3.0
    dark_current_e_per_s: float = 0.0
    sensitivity: tuple[float, float, float] = field(default=(4.0e6, 4.0e6, 4.0e6))

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0 or self.width % 2 or self.height % 2:
            raise ValueError(f"sensor size must be positive and even, got {self.width}×{self.height}")
        cfa_indices(self.pattern)
        if not 0 <= self.black_level < self.white_level <= 65535:
            raise ValueError("need 0 ≤ black_level < white_level ≤ 65535")
        if self.gain_e_per_dn <= 0 or self.read_noise_e < 0:
            raise ValueError("gain_e_per_dn must be > 0 and read_noise_e ≥ 0")
        if not (np.isfinite(self.dark_current_e_per_s) and self.dark_current_e_per_s >= 0):
            raise ValueError("dark_current_e_per_s must be a finite number ≥ 0")
        s = np.asarray(self.sensitivity, dtype=np.float64)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError("sensitivity must be three positive numbers (R, G, B)")
        object.__setattr__(self, "sensitivity", tuple(float(v) for v in s))

    @property
    def cfa(self) -> np.ndarray:
        """The Bayer pattern as a 2×2 array of channel indices (0 R, 1 G, 2 B)."""
        return cfa_indices(self.pattern)

    def channel_map(self) -> np.ndarray:
        """Channel index of every pixel, shape (height, width)."""
        return np.tile(self.cfa, (self.height // 2, self.width // 2))

    def mosaic(self, radiance) -> np.ndarray:
        """Each pixel's CFA channel of ``radiance`` (height, width, 3), as float64."""
        return mosaic(radiance, self.cfa, (self.height, self.width))

    def noise_sigma_dn(self, signal_dn) -> np.ndarray:
        """Standard deviation (DN) of the output at mean ``signal_dn`` above black,
        below saturation: √(S/K + (σ_r/K)² + 1/12)."""
        s = np.maximum(np.asarray(signal_dn, dtype=np.float64), 0.0)
        k = self.gain_e_per_dn
        return np.sqrt(s / k + (self.read_noise_e / k) ** 2 + 1.0 / 12.0)


def mosaic(radiance, cfa, shape=None) -> np.ndarray:
    """Pick each pixel's channel ``cfa[y % 2, x % 2]`` from (H, W, 3) ``radiance``."""
    rad = np.asarray(radiance)
    if rad.ndim != 3 or rad.shape[2] != 3:
        raise ValueError(f"radiance must be (H, W, 3), got shape {rad.shape}")
    if shape is not None and rad.shape[:2] != tuple(shape):
        raise ValueError(f"radiance is {rad.shape[1]}×{rad.shape[0]}, sensor is {shape[1]}×{shape[0]}")
    h, w = rad.shape[:2]
    out = np.empty((h, w), dtype=np.float64)
    for a in range(2):
        for b in range(2):
            out[a::2, b::2] = rad[a::2, b::2, int(cfa[a][b])]
    return out


def _mean_electrons(radiance, exposure_s: float, sensor: SensorModel) -> np.ndarray:
    if not (np.isfinite(exposure_s) and exposure_s > 0):
        raise ValueError(f"exposure must be a positive number of seconds, got {exposure_s}")
    if np.isnan(np.asarray(radiance)).any():  # anywhere: it means a bug upstream
        raise ValueError("radiance contains NaN")
    m = sensor.mosaic(radiance)
    if (m < 0).any():
        raise ValueError("radiance must be non-negative")
    s = np.asarray(sensor.sensitivity)[sensor.channel_map()]
    with np.errstate(over="ignore", invalid="ignore"):
        mu = (m * s + sensor.dark_current_e_per_s) * exposure_s
    # Anything above twice the full scale saturates whatever the noise does
    # (σ there is ~0.5 % of the signal), so capping keeps +inf and huge
    # values out of the Poisson sampler without changing any output.
    cap = 2.0 * (sensor.white_level + 1) * sensor.gain_e_per_dn + 1.0e4
    return np.minimum(np.nan_to_num(mu, nan=cap, posinf=cap), cap)


def expected_dn(radiance, exposure_s: float, sensor: SensorModel) -> np.ndarray:
    """Noise-free raw value black + μ_e/K per pixel (height, width), float64,
    before rounding and before the clip at the white level."""
    return sensor.black_level + _mean_electrons(radiance, exposure_s, sensor) / sensor.gain_e_per_dn


def expose(radiance, exposure_s: float, sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """One raw frame (height, width) uint16 of ``radiance`` seen for ``exposure_s``.

    Draws the Poisson shot noise first and the Gaussian read noise second from
    ``rng``, so a generator seeded alike gives the same frame bit for bit.
    """
    mu = _mean_electrons(radiance, exposure_s, sensor)
    electrons = rng.poisson(mu).astype(np.float64)
    electrons += rng.normal(0.0, sensor.read_noise_e, size=mu.shape)
    dn = np.rint(sensor.black_level + electrons / sensor.gain_e_per_dn)
    return np.clip(dn, 0, sensor.white_level).astype(np.uint16)
