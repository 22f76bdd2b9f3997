"""Pydantic models of every configuration file btfkit reads.

Units follow DESIGN.md: metres, seconds, radians in code; angles in a file
are in degrees only where the key's name says so (``*_deg``).  Unknown keys
are errors (a typo must not silently fall back to a default).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from ..reflectance import EXPONENT_MAX, EXPONENT_MIN, MAX_LOBES

Vec3 = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0)]
# Waits a device or a person could mean: beyond a day is a typo (and overflows
# the waits of threading and of sockets).
Timeout = Annotated[float, Field(gt=0, le=86400)]
# An exposure a camera can make: PTP's ExposureTime counts 0.1 ms in a u32
# (at most 429 496 s); timed exposures of real cameras end far below an hour.
ExposureSeconds = Annotated[float, Field(gt=0, le=3600)]


class _Model(BaseModel):
    # NaN and ±inf are refused in every float field (TOML has literals for
    # them; no setting means them, and they crash JSON writes and waits).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class IntrinsicsPrior(_Model):
    """Nominal intrinsics of a camera (the calibration refines them)."""

    width: int = Field(gt=0, le=65535, description="sensor width in pixels")
    height: int = Field(gt=0, le=65535, description="sensor height in pixels")
    focal_px: PositiveFloat
    cx: float | None = Field(default=None, description="principal point x; centre if omitted")
    cy: float | None = None
    dist: tuple[float, ...] = Field(
        default=(0.0, 0.0, 0.0, 0.0, 0.0),
        description="OpenCV distortion coefficients k1 k2 p1 p2 [k3 ...]",
    )

    @field_validator("dist")
    @classmethod
    def _dist_len(cls, v):
        if len(v) not in (4, 5, 8, 12, 14):
            raise ValueError("must have 4, 5, 8, 12 or 14 coefficients (OpenCV's models)")
        return v


class PosePrior(_Model):
    """Nominal pose: camera centre and the point it looks at (metres, dome frame)."""

    position: Vec3
    look_at: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 1.0, 0.0)

    @model_validator(mode="after")
    def _distinct(self):
        if self.position == self.look_at:
            raise ValueError("position and look_at must differ")
        return self


class CameraConfig(_Model):
    id: str = Field(min_length=1)
    serial: str = Field(min_length=1, description="identifies the camera (bus addresses change)")
    transport: Literal["sim", "usb", "ptpip"] = "sim"
    address: str | None = Field(default=None, description="e.g. ptpip:192.0.2.10:15740")
    pose: PosePrior
    intrinsics: IntrinsicsPrior


class LightConfig(_Model):
    id: str = Field(min_length=1)
    channel: int = Field(ge=0, le=511)
    position: Vec3
    intensity: tuple[float, float, float] = Field(
        default=(1.0, 1.0, 1.0),
        description="radiant intensity per channel (relative units: irradiance I/d² at normal incidence)",
    )

    @field_validator("intensity")
    @classmethod
    def _positive(cls, v):
        if any(not (x > 0) for x in v):
            raise ValueError("all components must be > 0")
        return v


class LightControllerConfig(_Model):
    protocol: Literal["btfkit", "enttec-dmx-pro"] = Field(
        default="btfkit", description="the controller's protocol: docs/light-protocol.md, or an ENTTEC DMX USB Pro")
    port: str = Field(default="sim", description="serial port, a pyserial URL, or 'sim'")
    baudrate: int = Field(default=115200, gt=0)
    timeout_s: Timeout = 1.0
    serial_number: str | None = Field(
        default=None, description="the controller to use; a device with another number is refused")
    candidates: str | None = Field(
        default=None, description="glob of ports to search when the controller re-enumerates, e.g. /dev/ttyUSB*")
    retries: int = Field(default=3, ge=0, le=20)
    watchdog_s: Timeout | None = Field(
        default=10.0, description="device watchdog: all off after this long without a frame (None: keep the device's)")
    level: int = Field(default=1000, ge=1, le=1000, description="level of a light that is on, per mille")


class SampleConfig(_Model):
    """The sample on its holder: the texel grid of the BTF."""

    rows: int = Field(gt=0, le=8192)
    cols: int = Field(gt=0, le=8192)
    pitch_m: PositiveFloat = Field(description="texel size in metres")
    marker_dictionary: str = "DICT_4X4_50"


class BoardConfig(_Model):
    """A ChArUco calibration board."""

    squares_x: int = Field(ge=3)
    squares_y: int = Field(ge=3)
    square_length_m: PositiveFloat
    marker_length_m: PositiveFloat
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    @model_validator(mode="after")
    def _marker_fits(self):
        if self.marker_length_m >= self.square_length_m:
            raise ValueError("marker_length_m must be smaller than square_length_m")
        return self


class CalibrationCheckConfig(_Model):
    """Pass/fail limits of the pre-measurement calibration check (rig file table ``[check]``)."""

    max_texel_displacement_px: PositiveFloat = Field(default=0.5, description="worst texel-grid shift")
    max_corner_rms_px: PositiveFloat = Field(default=0.5, description="board corners, reference vs now")
    # Pose changes from one view are confounded for narrow lenses (a turn
    # looks like a shift; a fronto-parallel view leaves both loose by
    # degrees and centimetres while every pixel agrees): reported always,
    # judged only when a limit is set.  The pixel limits above are the test.
    max_rotation_deg: PositiveFloat | None = None
    max_translation_mm: PositiveFloat | None = None
    min_corners: int = Field(default=8, ge=6)
    max_light_drift_percent: PositiveFloat = Field(
        default=2.0, description="a light's output (any channel) against the calibration's, on the white reference")


class SensorSimConfig(_Model):
    """Simulated sensor (Bayer, black/white level, noise)."""

    black_level: int = Field(default=512, ge=0)
    white_level: int = Field(default=16383, gt=0)
    gain_e_per_dn: PositiveFloat = 1.5
    read_noise_e: float = Field(default=3.0, ge=0)
    dark_current_e_per_s: float = Field(default=5.0, ge=0, le=1.0e6,
                                        description="thermal electrons per pixel per second (shot noise included)")
    sensitivity: tuple[float, float, float] = Field(
        default=(4.0e6, 4.0e6, 4.0e6),
        description="electrons per second per unit radiance, per channel",
    )

    @field_validator("sensitivity")
    @classmethod
    def _sensitivity_positive(cls, v):
        if any(not (x > 0) for x in v):
            raise ValueError("all components must be > 0")
        return v

    @model_validator(mode="after")
    def _levels(self):
        if self.white_level <= self.black_level:
            raise ValueError("white_level must exceed black_level")
        return self


class SimTimingConfig(_Model):
    """How long the simulated cameras take (exposure time is added by the camera)."""

    readout_s: float = Field(default=0.1, ge=0, le=60, description="sensor readout and file write, per frame")
    usb_bus_MBps: PositiveFloat = Field(default=35.0, description="bulk throughput of one USB bus, shared by its cameras")
    cameras_per_bus: int = Field(default=4, ge=1, description="cameras behind one host controller / hub")


class SimConfig(_Model):
    """Settings of the simulated dome (used when transports are 'sim')."""

    seed: int = 0
    supersample: int = Field(default=3, ge=1, le=8)
    sensor: SensorSimConfig = SensorSimConfig()
    camera_wire: Literal["usb", "ptpip"] = Field(
        default="usb", description="how the simulated cameras are reached: simulated USB bus or PTP/IP on loopback")
    timing: SimTimingConfig = SimTimingConfig()
    light_intensity_spread: float = Field(
        default=0.0, ge=0, le=0.5,
        description="relative standard deviation of each light's true intensity about the rig's nominal one (seeded)")
    light_colour_spread: float = Field(
        default=0.0, ge=0, le=0.2,
        description="relative standard deviation of each light's channel ratios about the nominal colour (seeded)")
    spectral_camera: Literal["Nikon 5100 (NPL)", "Sigma SDMerill (NPL)"] | None = Field(
        default=None,
        description="render every frame through this camera's measured spectral sensitivities (colour-science) under "
                    "the lights' LED spectrum; unset: an ideal linear Rec.709 camera")


SIM_TRUTH_CALIBRATION = "sim-truth"  # RigConfig.calibration: the simulator's exact calibration


class RigConfig(_Model):
    name: str = "rig"
    cameras: list[CameraConfig] = Field(min_length=1)
    lights: list[LightConfig] = Field(min_length=1)
    light_controller: LightControllerConfig = LightControllerConfig()
    sample: SampleConfig
    board: BoardConfig | None = None
    check: CalibrationCheckConfig = CalibrationCheckConfig()
    sim: SimConfig | None = None
    calibration: str | None = Field(
        default=None,
        description="the rig's current calibration file (relative to the rig file), copied into every session at "
                    f"capture start; {SIM_TRUTH_CALIBRATION!r}: the simulated dome's exact calibration")

    @model_validator(mode="after")
    def _unique(self):
        for what, values in (
            ("camera id", [c.id for c in self.cameras]),
            ("camera serial", [c.serial for c in self.cameras]),
            ("light id", [l.id for l in self.lights]),
            ("light channel", [l.channel for l in self.lights]),
        ):
            seen = set()
            for v in values:
                if v in seen:
                    raise ValueError(f"duplicate {what} {v!r}")
                seen.add(v)
        return self

    def camera(self, camera_id: str) -> CameraConfig:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise KeyError(camera_id)

    def light(self, light_id: str) -> LightConfig:
        for l in self.lights:
            if l.id == light_id:
                return l
        raise KeyError(light_id)

    def with_base(self, folder) -> "RigConfig":
        """This rig with its relative ``calibration`` path taken from ``folder`` (the rig file's)."""
        from pathlib import Path

        cal = self.calibration
        if cal is None or cal == SIM_TRUTH_CALIBRATION or Path(cal).is_absolute():
            return self
        return self.model_copy(update={"calibration": str((Path(folder) / cal).resolve())})


class ExposureConfig(_Model):
    """Exposure settings of a session plan.

    ``fixed``: every light gets ``brackets_s``.  ``auto``: a preview at
    ``brackets_s[0]`` per (camera, light); while more than
    ``max_saturated_fraction`` of the camera's sample region is saturated,
    shorter exposures ``step_stops`` apart are added, until the camera's
    shortest exposure (or ``max_brackets``, if set).  Pairs left above the
    fraction are listed in the session report and by ``dataset verify``.
    """

    mode: Literal["fixed", "auto"] = "auto"
    brackets_s: list[ExposureSeconds] = Field(default=[1.0 / 30.0], min_length=1)
    step_stops: PositiveFloat = Field(default=4.0, le=20)
    max_brackets: int | None = Field(
        default=None, ge=1, le=16, description="cap on auto brackets per pair (default: none, the camera's limit)")
    max_saturated_fraction: float = Field(
        default=0.001, ge=0, lt=1, description="auto: add brackets while more of the sample region is saturated")
    iso: int = Field(default=100, gt=0, le=65535, description="PTP's ExposureIndex is a u16")


class FaultPolicy(_Model):
    """What a session does when devices misbehave (see docs/sessions.md)."""

    capture_retries: int = Field(default=2, ge=0, le=20, description="re-triggers after a capture that produced no object")
    reconnect_retries: int = Field(default=3, ge=0, le=20, description="reconnects (found again by serial number) per frame")
    corrupt_retries: int = Field(default=2, ge=0, le=20, description="downloads again of a frame that fails the check")
    reconnect_backoff_s: float = Field(default=0.5, ge=0, le=600, description="first wait before a reconnect; doubles")
    pair_retries: int = Field(default=1, ge=0, le=10,
                              description="passes over the (camera, light) pairs that failed, after the others")
    max_light_failures: int = Field(default=3, ge=1,
                                    description="stop the session after this many lights in a row failed to switch")
    operation_timeout_s: Timeout = 20.0
    capture_timeout_s: Timeout = 100.0
    disk_margin: float = Field(default=1.5, ge=1.0, description="free space needed = this × the next light's estimate")


class PostConfig(_Model):
    """What the scheduler does after a capture that completed (plan table ``[post]``)."""

    run: bool = Field(default=False, description="run `btfkit run` on the session (process, fit, renders, report)")
    out: str | None = Field(default=None, description="its output folder (default: SESSION-run beside the session)")
    config: str | None = Field(default=None, description="its run TOML (`btfkit run --config`)")
    scheduler: str | None = Field(default=None, description="Dask scheduler address (`btfkit run --scheduler`)")


class SessionPlan(_Model):
    sample_id: str = Field(min_length=1)
    notes: str = ""
    cameras: list[str] | Literal["all"] = "all"
    lights: list[str] | Literal["all"] = "all"
    exposure: ExposureConfig = ExposureConfig()
    output: str | None = None
    faults: FaultPolicy = FaultPolicy()
    reference_calibration: str | None = Field(
        default=None, description="calibration file to check the rig against before the session (scheduler hook)")
    post: PostConfig = PostConfig()


class ProcessingConfig(_Model):
    """Options of the processing stage (``btfkit process --config``, ``[processing]`` of a run TOML):
    raw frames of a capture dataset to a BTF cube (docs/processing.md)."""

    working_space: Literal["sRGB", "ACEScg"] = Field(
        default="sRGB", description="linear RGB primaries of the cube's values")
    cos_included: bool = Field(
        default=True, description="the cube's values are f_r·cos θ_i (the measured quantity); false is refused")
    saturation_margin: float = Field(
        default=0.98, gt=0, le=1,
        description="a photosite at or above black + margin·(white − black) counts as saturated")
    tile: int = Field(default=32, ge=4, le=1024, description="texel tile edge of the cube's chunks")
    colour_matrix: Literal["dng", "identity", "calibration"] | tuple[Vec3, Vec3, Vec3] = Field(
        default="dng", description="camera RGB → XYZ: the raw file's matrices, the identity, each camera's colour chart "
                                   "fit in the calibration file (`btfkit calibrate colour`), or a 3×3 (rows)")
    chromatic_adaptation: Literal["Bradford", "CAT02"] = Field(
        default="Bradford", description="white-point adaptation from the scene illuminant to the working space's")
    dark_frames: dict[str, list[str]] = Field(
        default_factory=dict, description="camera id → dark raw files (relative to the dataset folder)")
    flat_fields: dict[str, list[str]] = Field(
        default_factory=dict, description="camera id → flat-field raw files (relative to the dataset folder)")
    exposure_ratio: Literal["estimate", "warn", "exif"] = Field(
        default="estimate", description="HDR: bracket ratios measured from the pixels, only checked, or as the files say")
    exposure_ratio_tolerance: PositiveFloat = Field(
        default=0.01, description="relative disagreement of a measured bracket ratio with the files' that is reported")
    reference_iso: PositiveFloat = Field(default=100.0, le=1e7, description="the gain the output rate refers to")
    resample_to: Literal["none", "bonn81"] = Field(
        default="none", description="keep the measured directions, or resample onto the Bonn 81×81 set")
    resample_interpolation: Literal["barycentric", "nearest"] = Field(
        default="barycentric", description="how resampling interpolates between measured directions")
    resample_max_angle_deg: PositiveFloat = Field(
        default=10.0, description="a target direction farther than this from every measured one is masked")
    max_view_theta_deg: float = Field(
        default=85.0, gt=0, le=90,
        description="texels seen more grazing than this are masked unseen (their footprint is a sliver of a pixel)")
    memory_bytes: int = Field(
        default=256 << 20, ge=1, description="staging buffer of the streaming cube writer, in bytes")

    @field_validator("colour_matrix")
    @classmethod
    def _invertible(cls, v):
        if isinstance(v, tuple):
            import numpy as np

            m = np.asarray(v, dtype=np.float64)
            scale = float(np.abs(m).max())
            # singular (e.g. all zeros): every colour would map to black or a line
            if scale == 0 or abs(float(np.linalg.det(m))) <= 1e-9 * scale**3:
                raise ValueError("the 3×3 matrix is singular (it must map camera RGB onto all of XYZ)")
        return v

    @field_validator("cos_included")
    @classmethod
    def _cos_included(cls, v):
        if not v:
            raise ValueError("false is not supported: the measured value includes cos θ_i (set true or leave it out)")
        return v


#: Speed/accuracy modes of the Lafortune fit, fastest first.
FIT_MODES = ("fast", "balanced", "accurate")

#: Initial single-lobe guesses ((C_x, C_y, C_z), n): standard (mirror)
#: reflection at exponents a decade apart, two anisotropic lobes and a
#: retro-reflective one.
DEFAULT_STARTS: tuple = (
    ((-1.0, -1.0, 1.0), 3.0),
    ((-1.0, -1.0, 1.0), 30.0),
    ((-1.0, -1.0, 1.0), 300.0),
    ((-1.0, -1.0, 1.0), 3000.0),
    ((-1.0, -0.5, 1.0), 30.0),
    ((-0.5, -1.0, 1.0), 30.0),
    ((1.0, 1.0, 1.0), 10.0),
)


class LafortuneFitConfig(_Model):
    """Every knob of the Lafortune fit, per texel and per cube (the solver's options,
    :class:`btfkit.fitting.options.FitOptions`); docs/fitting.md has the measured trade of the modes."""

    n_lobes: int = Field(default=1, ge=0, le=MAX_LOBES, description="lobes per texel; with select the most tried")
    cos_included: bool = Field(default=True, description="the cube's values are f_r·cos θ_i")
    isotropic: StrictBool | None = Field(
        default=False, description="true ties C_x = C_y in every lobe, false leaves them free, "
                                   "null lets select choose (without select null means false)")
    max_lobe_albedo: PositiveFloat | None = Field(
        default=1.0, description="bound on α = ρ_s·2π/(n₁ + 2), the light fraction the lobes reflect at normal "
                                 "incidence (1: energy conservation in sr⁻¹); null leaves ρ_s unbounded above")
    mode: Literal["fast", "balanced", "accurate"] = Field(
        default="balanced", description="accurate: nlopt per texel from the best screened starts; balanced: the "
                                        "fast result, then one nlopt run per texel; fast: batched Levenberg–Marquardt "
                                        "over a tile's texels at once (k-means materials with clusters > 0)")
    fast_directions: int = Field(
        default=256, ge=8, description="fast: size of the reduced problems (a stratified subset of the samples for "
                                       "screening and the first pass; direction groups for the second)")
    fast_highlight_directions: int = Field(
        default=256, ge=0, description="fast: directions per texel where its first-pass lobes are largest, taken "
                                       "one by one in the second pass")
    fast_refine_iterations: int = Field(
        default=3, ge=0, description="fast: LM iterations on every direction for texels the reduced passes left "
                                     "more than a noise variance above their optimum (0: none)")
    fast_iterations: int = Field(default=30, ge=1, description="fast: Levenberg–Marquardt iterations per pass")
    clusters: int = Field(default=0, ge=0, description="fast: k-means materials per tile (0: off)")
    select: Literal["bic", "tolerance"] | None = Field(
        default=None, description="choose the model per texel over 0..n_lobes lobes, iso/aniso: by BIC or by the "
                                  "simplest within tolerance (null: exactly n_lobes)")
    tolerance: PositiveFloat | None = Field(
        default=None, description="relative RMSE target of select 'tolerance' (and of the residual rank when "
                                  "residual_rank is null)")
    residual_rank: int | None = Field(
        default=0, ge=0, description="rank of the residual s(x)·H(ω_i, ω_r) (0: none; null: chosen up to "
                                     "residual_max_rank by select's criterion, BIC without one)")
    residual_max_rank: int = Field(default=8, ge=1, description="the largest residual rank a chosen rank may take")
    algorithm: str = Field(
        default="LD_SLSQP", description="nlopt local algorithm of accurate and balanced (LD_*: analytic gradient, "
                                        "LN_*: derivative-free)")
    max_evals: int = Field(default=200, ge=1, description="objective evaluations per nlopt run")
    xtol_rel: float = Field(default=1e-7, gt=0, lt=1,
                            description="relative step tolerance of the local runs (absolute near zero)")
    starts: tuple[tuple[Vec3, float], ...] = Field(
        default=DEFAULT_STARTS, description="single-lobe initial guesses ((C_x, C_y, C_z), n); lobe j > 1 of a "
                                            "multi-lobe start takes guess (i + j) mod len(starts) at 0.9 C")
    random_starts: int = Field(
        default=0, ge=0, description="extra starts, C uniform in [−1, 1]³ and log n uniform, drawn once from seed")
    n_refine: int = Field(default=2, ge=1, description="how many of the screened starts nlopt refines")
    holdout: float = Field(default=0.0, ge=0.0, lt=1.0,
                           description="fraction of view and of light directions left out of the fit")
    holdout_seed: int = Field(default=0, description="seed of the held-out directions")
    subtract_basis: str | None = Field(
        default=None, description="a fit folder whose basis is subtracted before the lobes are fitted (hybrids)")
    seed: int = Field(default=0, description="every random choice: starts, direction subsets, k-means")
    dtype: Literal["float64", "float32"] = Field(default="float64", description="output float dtype")

    @field_validator("dtype", mode="before")
    @classmethod
    def _dtype_name(cls, v):
        if not isinstance(v, str):  # numpy's float64 / float32 (types or dtypes)
            import numpy as np

            try:
                return np.dtype(v).name
            except TypeError:
                return v
        return v

    @field_validator("algorithm")
    @classmethod
    def _nlopt_local(cls, v):
        import nlopt

        # AUGLAG needs a subsidiary optimiser and constraints this fit has not
        if not hasattr(nlopt, v) or not v.startswith(("LD_", "LN_")) or "AUGLAG" in v:
            raise ValueError(f"{v!r} is not an nlopt local algorithm (LD_* or LN_*)")
        return v

    @field_validator("starts")
    @classmethod
    def _starts(cls, v):
        for i, (c, n) in enumerate(v):
            if not max(abs(x) for x in c) > 0:
                raise ValueError(f"[{i}]: C must not be all zero")
            if not EXPONENT_MIN <= n <= EXPONENT_MAX:
                raise ValueError(f"[{i}]: n = {n} outside [{EXPONENT_MIN}, {EXPONENT_MAX}]")
        return v

    @model_validator(mode="after")
    def _consistent(self):
        if self.select == "tolerance" and self.tolerance is None:
            raise ValueError("select 'tolerance' needs a tolerance")
        if self.n_lobes > 0 and len(self.starts) + self.random_starts == 0:
            raise ValueError("no start for a lobe fit (starts is empty and random_starts 0)")
        return self


class FittingConfig(_Model):
    """Options of the fit stage (``btfkit fit --config``, ``[fit]`` of a run TOML): what represents the
    BTF and how the Lafortune lobes are fitted (docs/fitting.md).  Every key is a ``btfkit fit`` option."""

    representation: Literal["lafortune", "factorized", "local", "hybrid", "guided", "auto"] | None = Field(
        default=None, description="what represents the BTF; default lafortune, or auto when a budget is given")
    lobes: int = Field(default=1, ge=0, le=MAX_LOBES, description="number of lobes; with select the most tried")
    mode: Literal["fast", "balanced", "accurate"] = Field(
        default=LafortuneFitConfig.model_fields["mode"].default, description="speed/accuracy trade")
    lobe_type: Literal["aniso", "iso", "auto"] = Field(
        default="aniso", description="anisotropic lobes, isotropic (C_x = C_y), or chosen per texel (needs select)")
    select: Literal["bic", "tolerance"] | None = Field(
        default=None, description="choose lobes per texel by BIC or by tolerance")
    tolerance: PositiveFloat | None = Field(
        default=None, description="relative RMSE target: of each texel's lobes with the lafortune representation "
                                  "(implies select 'tolerance'), of the whole material with another one")
    residual_rank: int | Literal["auto"] = Field(default=0, description="rank of the lobes' residual basis, or auto")
    clusters: int = Field(default=0, ge=0, description="fast mode: k-means materials per tile (0: off)")
    budget: PositiveFloat | None = Field(default=None, description="floats per texel the representation may use")
    holdout: float = Field(default=0.0, ge=0.0, lt=1.0, description="fraction of views and lights held out")
    rank: tuple[int, ...] | None = Field(default=None, description="fixed basis rank: [K] or [KY, KC]")
    colour: Literal["rgb", "luma-chroma"] | None = Field(
        default=None, description="bases per RGB channel or for luminance and colour differences")
    basis_clusters: int = Field(default=8, ge=2, description="texel clusters of the local representation")
    seed: int = Field(default=0, description="seed of the starts, clusters and hold-out")

    @model_validator(mode="after")
    def _consistent(self):
        if isinstance(self.residual_rank, int) and self.residual_rank < 0:
            raise ValueError("residual_rank must be ≥ 0 or 'auto'")
        if self.lobe_type == "auto" and self.select is None and self.tolerance is None:
            raise ValueError("lobe_type 'auto' needs select (or tolerance)")
        if self.select is not None and self.chosen_representation != "lafortune":
            raise ValueError(f"select: per-texel lobe selection applies to representation 'lafortune', "
                             f"not {self.chosen_representation!r}")
        if self.rank is not None and not (1 <= len(self.rank) <= 2 and all(k >= 1 for k in self.rank)):
            raise ValueError("rank must be [K] or [KY, KC], each ≥ 1")
        return self

    @property
    def chosen_representation(self) -> str:
        return self.representation or ("auto" if self.budget is not None else "lafortune")

    def lafortune(self, cos_included: bool = True) -> dict:
        """The :class:`LafortuneFitConfig` fields these options set (the rest keep their defaults)."""
        return dict(n_lobes=self.lobes, isotropic={"aniso": False, "iso": True, "auto": None}[self.lobe_type],
                    cos_included=cos_included, mode=self.mode,
                    select=self.select or ("tolerance" if self.tolerance is not None else None),
                    tolerance=self.tolerance, residual_rank=None if self.residual_rank == "auto" else self.residual_rank,
                    clusters=self.clusters, seed=self.seed)
