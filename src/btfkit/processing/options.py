"""Processing options: :class:`btfkit.config.ProcessingConfig` plus the
fields this stage reads that the configuration may not have yet (read with
defaults, so an older configuration keeps working).

Fields (type, default):

- working_space "sRGB" | "ACEScg" ("sRGB"); cos_included bool (True);
  tile int (32); saturation_margin float (0.98: a photosite at or above
  black + margin·(white − black) counts as saturated).
- colour_matrix "dng" | "identity" | 3×3 list ("dng"), chromatic_adaptation
  "Bradford" | "CAT02" ("Bradford"): see :mod:`.colour`.
- dark_frames {camera id: [raw paths]} ({}), flat_fields {camera id: [raw
  paths]} ({}): see :mod:`.calframes`; relative paths are relative to the
  dataset folder.
- exposure_ratio "estimate" | "warn" | "exif" ("estimate"),
  exposure_ratio_tolerance float (0.01): see :mod:`.hdr`.
- reference_iso float (100): the gain the output rate refers to.
- resample_to "none" | "bonn81" ("none"), resample_interpolation
  "barycentric" | "nearest" ("barycentric"), resample_max_angle_deg float
  (10): see :mod:`.resample`.
- max_view_theta_deg float (85): texels seen more grazing than this are
  masked ``unseen`` (their footprint is a sliver of a pixel).
- memory_bytes int (256 MiB): the staging block (see
  :mod:`btfkit.store.cube`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

__all__ = ["ProcessingOptions"]


@dataclass(frozen=True)
class ProcessingOptions:
    working_space: str = "sRGB"
    cos_included: bool = True
    saturation_margin: float = 0.98
    tile: int = 32
    colour_matrix: object = "dng"
    chromatic_adaptation: str = "Bradford"
    dark_frames: dict = field(default_factory=dict)
    flat_fields: dict = field(default_factory=dict)
    exposure_ratio: str = "estimate"
    exposure_ratio_tolerance: float = 0.01
    reference_iso: float = 100.0
    resample_to: str = "none"
    resample_interpolation: str = "barycentric"
    resample_max_angle_deg: float = 10.0
    memory_bytes: int = 256 << 20
    max_view_theta_deg: float = 85.0

    @classmethod
    def from_config(cls, config=None, **overrides) -> "ProcessingOptions":
        """Options from a ProcessingConfig (or any object with these
        attributes; missing ones take the defaults), then ``overrides``."""
        if isinstance(config, ProcessingOptions):
            return replace(config, **overrides)
        base = cls()
        values = {f.name: getattr(config, f.name, getattr(base, f.name)) for f in fields(cls)} if config is not None else {}
        values.update(overrides)
        return cls(**values)
