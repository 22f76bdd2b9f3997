"""The ``btfkit run`` configuration (``--config run.toml``).

Three tables, each optional::

    [processing]   as a processing TOML (btfkit process --config): ProcessingConfig
    [fit]          as a fit TOML (btfkit fit --config): FittingConfig
    [render]       the report's renders: image size, preview and turntable
                   directions, how many measured-vs-fitted pairs

plus ``workers`` (local processes; results do not depend on it).  Angles
are in degrees (``*_deg``: θ, φ of the sample frame).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .models import FittingConfig, ProcessingConfig, _Model

__all__ = ["RunFitConfig", "RunRenderConfig", "RunConfig"]

Angles = tuple[float, float]


#: The fit stage of a run: the options of ``btfkit fit`` (docs/fitting.md).
RunFitConfig = FittingConfig


class RunRenderConfig(_Model):
    """The renders of the report (offscreen, the viewer's shaders)."""

    size: int = Field(default=384, ge=32, le=4096, description="square image side in pixels")
    preview_view_deg: Angles = Field(default=(35.0, 270.0), description="(θ, φ) of the preview's viewer")
    preview_light_deg: Angles = Field(default=(30.0, 90.0), description="(θ, φ) of the preview's light")
    turntable_frames: int = Field(default=12, ge=0, le=360, description="frames of the turntable (0: none)")
    turntable_mesh: Literal["plane", "sphere", "cylinder"] = Field(
        default="sphere", description="the shape the material is rendered on")
    turntable_view_deg: Angles = Field(default=(45.0, 270.0), description="(θ, φ) of the turntable's viewer")
    turntable_light_deg: Angles = Field(default=(40.0, 120.0), description="(θ, φ) of the turntable's light")
    pairs: int = Field(default=4, ge=0, le=16, description="measured-vs-fitted (view, light) image pairs")


class RunConfig(_Model):
    processing: ProcessingConfig = Field(default=ProcessingConfig(), description="the processing stage")
    fit: FittingConfig = Field(default=FittingConfig(), description="the fit stage")
    render: RunRenderConfig = Field(default=RunRenderConfig(), description="the report's renders")
    workers: int | None = Field(default=None, ge=1, description="local processes (default: all cores)")
