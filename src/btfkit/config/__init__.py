"""Configuration: pydantic models loaded from TOML, and the embedded default rig."""

from .loading import default_rig, load_toml, parse_toml
from .models import (
    BoardConfig,
    CalibrationCheckConfig,
    CameraConfig,
    ExposureConfig,
    FaultPolicy,
    FittingConfig,
    IntrinsicsPrior,
    LightConfig,
    LightControllerConfig,
    PosePrior,
    ProcessingConfig,
    RigConfig,
    SampleConfig,
    SensorSimConfig,
    SessionPlan,
    SimConfig,
    SimTimingConfig,
)
from .run import RunConfig, RunFitConfig, RunRenderConfig

__all__ = [
    "BoardConfig",
    "CalibrationCheckConfig",
    "CameraConfig",
    "ExposureConfig",
    "FaultPolicy",
    "FittingConfig",
    "IntrinsicsPrior",
    "LightConfig",
    "LightControllerConfig",
    "PosePrior",
    "ProcessingConfig",
    "RigConfig",
    "RunConfig",
    "RunFitConfig",
    "RunRenderConfig",
    "SampleConfig",
    "SensorSimConfig",
    "SessionPlan",
    "SimConfig",
    "SimTimingConfig",
    "default_rig",
    "load_toml",
    "parse_toml",
]
