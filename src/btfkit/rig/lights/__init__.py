"""btfkit.rig.lights: the dome light controller.

``protocol`` builds and parses the frames of the line-based ASCII protocol
(``docs/light-protocol.md``); ``client.LightController`` speaks it over any
pyserial port; ``link.DomeLights`` is the capture session's ``LightLink``;
``safety.ExitGuard`` switches the lights off however the program ends.
The simulated controller is ``btfkit.rig.sim.light_controller``.
"""
