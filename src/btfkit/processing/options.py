"""Processing options: :class:`btfkit.config.ProcessingConfig`, the one
definition of this stage's fields (defaults, ranges and help there, listed in
docs/configuration.md), with the construction the stage's code uses."""

from __future__ import annotations

from pydantic import ValidationError

from ..config.loading import format_validation_error
from ..config.models import ProcessingConfig
from ..errors import ConfigError

__all__ = ["ProcessingOptions"]


class ProcessingOptions(ProcessingConfig):
    """:class:`btfkit.config.ProcessingConfig` built in code: a value out of
    range raises :class:`ConfigError` naming the field."""

    def __init__(self, **values):
        try:
            super().__init__(**values)
        except ValidationError as e:
            raise ConfigError(format_validation_error("ProcessingOptions", e)) from None

    @classmethod
    def from_config(cls, config=None, **overrides) -> "ProcessingOptions":
        """Options from a ProcessingConfig (or any object with these
        attributes; missing ones take the defaults), then ``overrides``."""
        if config is None:
            values = {}
        elif isinstance(config, ProcessingConfig):
            values = dict(config)
        else:
            values = {k: getattr(config, k) for k in cls.model_fields if hasattr(config, k)}
        return cls(**{**values, **overrides})
