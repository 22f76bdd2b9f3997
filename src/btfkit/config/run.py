"""The ``btfkit run`` configuration (``--config run.toml``).

Three tables, each optional::

    [processing]   as a processing TOML (btfkit process --config)
    [fit]          the options of btfkit fit (representation, lobes, mode, …)
    [render]       the report's renders: image size, preview and turntable
                   directions, how many measured-vs-fitted pairs

plus ``workers`` (local processes; results do not depend on it).  Angles
are in degrees (``*_deg``: θ, φ of the sample frame).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from .models import PositiveFloat, ProcessingConfig, _Model

__all__ = ["RunFitConfig", "RunRenderConfig", "RunConfig"]

Angles = tuple[float, float]


class RunFitConfig(_Model):
    """The fit stage: the options of ``btfkit fit`` (docs/fitting.md)."""

    representation: Literal["lafortune", "factorized", "local", "hybrid", "guided", "auto"] | None = Field(
        default=None, description="what represents the BTF; default lafortune, or auto when a budget is given")
    lobes: int = Field(default=1, ge=0, le=3)
    mode: Literal["fast", "balanced", "accurate"] = "balanced"
    lobe_type: Literal["aniso", "iso", "auto"] = "aniso"
    select: Literal["bic", "tolerance"] | None = None
    tolerance: PositiveFloat | None = None
    residual_rank: int | Literal["auto"] = Field(default=0, description="rank of the lobes' residual basis, or auto")
    clusters: int = Field(default=0, ge=0, description="fast mode: k-means materials per tile (0: off)")
    budget: PositiveFloat | None = Field(default=None, description="floats per texel the representation may use")
    holdout: float = Field(default=0.0, ge=0.0, lt=1.0, description="fraction of views and lights held out")
    rank: tuple[int, ...] | None = Field(default=None, description="fixed basis rank: [K] or [KY, KC]")
    colour: Literal["rgb", "luma-chroma"] | None = None
    basis_clusters: int = Field(default=8, ge=2)
    seed: int = 0

    @model_validator(mode="after")
    def _consistent(self):
        if isinstance(self.residual_rank, int) and self.residual_rank < 0:
            raise ValueError("residual_rank must be ≥ 0 or 'auto'")
        if self.lobe_type == "auto" and self.select is None and self.tolerance is None:
            raise ValueError("lobe_type 'auto' needs select (or tolerance)")
        if self.select is not None and self.chosen_representation != "lafortune":
            raise ValueError(f"select: per-texel lobe selection applies to representation 'lafortune', "
                             f"not {self.chosen_representation!r}")
        return self

    @property
    def chosen_representation(self) -> str:
        return self.representation or ("auto" if self.budget is not None else "lafortune")


class RunRenderConfig(_Model):
    """The renders of the report (offscreen, the viewer's shaders)."""

    size: int = Field(default=384, ge=32, le=4096, description="square image side in pixels")
    preview_view_deg: Angles = (35.0, 270.0)
    preview_light_deg: Angles = (30.0, 90.0)
    turntable_frames: int = Field(default=12, ge=0, le=360)
    turntable_mesh: Literal["plane", "sphere", "cylinder"] = "sphere"
    turntable_view_deg: Angles = (45.0, 270.0)
    turntable_light_deg: Angles = (40.0, 120.0)
    pairs: int = Field(default=4, ge=0, le=16, description="measured-vs-fitted (view, light) image pairs")


class RunConfig(_Model):
    processing: ProcessingConfig = ProcessingConfig()
    fit: RunFitConfig = RunFitConfig()
    render: RunRenderConfig = RunRenderConfig()
    workers: int | None = Field(default=None, ge=1, description="local processes (default: all cores)")
