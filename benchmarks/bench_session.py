"""Session benchmark: a whole capture session against its critical path.

A dome of N cameras on USB buses (``--per-bus`` cameras share one bus's
bandwidth) and L lights, fixed brackets, run by the real session runner
through the real clients: PTP over the simulated USB backend, lights over
the simulated controller on a pty, frames written, fsynced and journaled
into a dataset.  The simulated cameras follow a timing model whose clock
is scaled (``--scale``) so a dome-sized session runs in minutes; objects
are small, and the bus bandwidth is scaled down with them so that each
object occupies its bus as long as a real raw file would (``--real-mb``
at ``--real-mbps``, times the scale).

The critical path per light is what the timing model alone needs: every
bracket's exposure and readout, plus the busiest bus's transfer of all its
cameras' frames — the cameras expose together and then share their buses.
A strict lower bound (any schedule) is also shown: the first bracket's
exposure and readout plus the busiest bus's transfers, or one camera's
exposures, readouts and downloads, whichever is longer.  The session's
wall time is compared with both, measured in the same run.

The simulated cameras run in the benchmark's own process, so their work
competes with the client's for the CPU: the faster the scaled clock, the
more that shows (on 2 cores, 81 cameras × 81 lights: 1.025× at the default
``--scale 0.5``, 1.035-1.06× at 0.25, 1.2-1.4× at 0.1; 8 cameras: 1.00× at
0.1).

    python benchmarks/bench_session.py              # 81 cameras, 81 lights, 3 brackets (about 12 minutes)
    python benchmarks/bench_session.py --smoke      # seconds
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.rig.camera_link import PTPCameraLink
from btfkit.rig.lights.client import LightController
from btfkit.rig.lights.link import DomeLights, channels_of_rig
from btfkit.rig.ptp.client import exposure_from_ptp, exposure_to_ptp
from btfkit.rig.session import run_session
from btfkit.rig.sim.light_controller import SimLightController
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.timing import TimingModel
from btfkit.rig.sim.usb_backend import SimUSBBackend


def dome_rig(n_cameras: int, n_lights: int):
    """The default rig with its first camera and light repeated (poses do not matter here)."""
    rig = default_rig()
    cam, light = rig.cameras[0], rig.lights[0]
    cameras = [cam.model_copy(update={"id": f"c{i:03d}", "serial": f"BENCH{i:04d}"}) for i in range(n_cameras)]
    lights = [light.model_copy(update={"id": f"L{i:03d}", "channel": i}) for i in range(n_lights)]
    return rig.model_copy(update={"cameras": cameras, "lights": lights})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="a seconds-long run, for CI")
    p.add_argument("--cameras", type=int, default=81)
    p.add_argument("--lights", type=int, default=81)
    p.add_argument("--per-bus", type=int, default=8, help="cameras per USB bus")
    p.add_argument("--brackets", type=float, nargs="+", default=[1 / 30, 1 / 500, 1 / 8000], help="exposure times, s")
    p.add_argument("--readout", type=float, default=0.15, help="real readout time per frame, s")
    p.add_argument("--real-mb", type=float, default=25.0, help="real raw file size, MB")
    p.add_argument("--real-mbps", type=float, default=35.0, help="real bus bandwidth, MB/s")
    p.add_argument("--size-kb", type=float, default=128.0, help="simulated object size, kB")
    p.add_argument("--scale", type=float, default=0.5, help="simulated seconds per real second")
    p.add_argument("--out", default=None, help="dataset folder (default: a temporary one)")
    a = p.parse_args(argv)
    if a.smoke:
        a.cameras, a.lights, a.per_bus, a.size_kb = 4, 3, 2, 16.0
    size = int(a.size_kb * 1000)
    # an object occupies its bus as long as the real file would, times the scale
    bus_time = a.real_mb / a.real_mbps * a.scale
    timing = TimingModel(exposure_scale=a.scale, readout_s=a.readout * a.scale, bus_bandwidth_Bps=size / bus_time)
    rig = dome_rig(a.cameras, a.lights)
    blob = bytes(range(256)) * (size // 256) + bytes(size % 256)
    responders = [PTPResponder(lambda t, iso: blob, serial=c.serial, timing=timing) for c in rig.cameras]
    backend = SimUSBBackend(responders, timing=timing, cameras_per_bus=a.per_bus)
    plan = SessionPlan(sample_id="bench", exposure=ExposureConfig(mode="fixed", brackets_s=a.brackets))

    # what the cameras will really use (ExposureTime has 0.1 ms steps)
    used = [exposure_from_ptp(exposure_to_ptp(t)) for t in a.brackets]
    per_bus = [min(a.per_bus, a.cameras - b * a.per_bus) for b in range(math.ceil(a.cameras / a.per_bus))]
    busiest = max(per_bus) * len(used) * timing.transfer_time(size)
    expose = sum(timing.capture_delay(t) for t in used)
    critical = a.lights * (expose + busiest)
    strict = a.lights * max(timing.capture_delay(used[0]) + busiest, expose + len(used) * timing.transfer_time(size))

    with tempfile.TemporaryDirectory(prefix="btfkit-bench-session-") as tmp:
        out = Path(a.out) if a.out else Path(tmp) / "session"
        with SimLightController("BENCH-LC", link_dir=tmp).start() as sim_lc:
            controller = LightController(sim_lc.port, serial_number="BENCH-LC", guard=False).open()
            links = {c.id: PTPCameraLink(c.id, c.serial, f"usb:{c.serial}", transport_options={"backend": backend},
                                         check=None).open() for c in rig.cameras}
            try:
                t0 = time.perf_counter()
                report = run_session(rig, plan, out, links, DomeLights(controller, channels_of_rig(rig)))
                wall = time.perf_counter() - t0
            finally:
                for link in links.values():
                    link.close()
                controller.close()
        frames = len(report.dataset.frames)
    assert report.complete and frames == a.cameras * a.lights * len(used), (report.status, frames)

    print(f"session benchmark: {a.cameras} cameras on {len(per_bus)} USB buses ({a.per_bus} per bus), {a.lights} lights, "
          f"{len(used)} brackets; sim clock ×{a.scale:g}; {size / 1e3:.0f} kB objects each holding its bus "
          f"{timing.transfer_time(size) * 1e3:.0f} ms (a {a.real_mb:g} MB raw at {a.real_mbps:g} MB/s, scaled)")
    head = f"{'':<34} {'seconds':>9} {'per light':>10} {'wall / this':>12}"
    print(head)
    print("-" * len(head))
    for name, value in (("critical path (timing model)", critical), ("strict lower bound (any schedule)", strict),
                        ("session wall time", wall)):
        print(f"{name:<34} {value:>9.2f} {value / a.lights:>10.3f} {wall / value:>12.3f}")
    print(f"frames {frames}, {frames / wall:.0f} frames/s; target: wall / critical path ≤ 1.05")
    return 0


if __name__ == "__main__":
    sys.exit(main())
