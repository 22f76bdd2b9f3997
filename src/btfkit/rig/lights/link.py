"""``DomeLights``: the session runner's ``LightLink`` on a light controller.

The runner names lights by id; the controller knows channels.  This maps one
to the other through the rig's light table and switches with
``set_only``, so that after every call exactly the asked-for light is on and
the controller's own ``STATE?`` has confirmed it.
"""

from __future__ import annotations

from typing import Mapping

from ...errors import ConfigError
from . import protocol as P
from .client import LightController

__all__ = ["DomeLights", "channels_of_rig"]


def channels_of_rig(rig) -> dict[str, int]:
    """{light id: channel} from a ``RigConfig``'s ``lights``."""
    return {light.id: light.channel for light in rig.lights}


class DomeLights:
    """``set_light(light_id | None)`` over ``controller``; ``level`` per mille."""

    def __init__(self, controller: LightController, channels: Mapping[str, int], level: int = P.LEVEL_MAX):
        for lid, ch in channels.items():
            if not 0 <= ch < P.N_CHANNELS:
                raise ConfigError(f"lights: light {lid!r}: channel {ch} not in 0..{P.N_CHANNELS - 1}")
        if not 0 < level <= P.LEVEL_MAX:
            raise ConfigError(f"lights: level {level} not in 1..{P.LEVEL_MAX}")
        self.controller = controller
        self.channels = dict(channels)
        self.level = level

    def set_light(self, light_id: str | None) -> None:
        """Exactly this light on (None: all off), verified on the device."""
        if light_id is None:
            self.controller.all_off(verify=True)
            return
        if light_id not in self.channels:
            raise ConfigError(f"lights: no channel for light {light_id!r}")
        self.controller.set_only(self.channels[light_id], self.level)
