"""Session benchmark: a whole capture session against its critical path.

A dome of N cameras in groups sharing one link's bandwidth (``--per-bus``
cameras to a USB bus) and L lights, fixed brackets, run by the real session
runner through the real clients, lights over the simulated controller on a
pty, frames written, fsynced and journaled into a dataset.  The frames are
DNGs with a raw-image digest, checked by the link's default frame check.
The simulated cameras follow a timing model whose clock is scaled
(``--scale``) so a dome-sized session runs in minutes; objects are small,
and the bandwidth is scaled down with them so that each object occupies its
link as long as a real raw file would (``--real-mb`` at ``--real-mbps``,
times the scale).

Two placements of the cameras (``--where``):

* ``out`` (the figure that counts): the cameras run in worker processes, a
  process per bus (:class:`~btfkit.rig.sim.ptpip_farm.CameraFarm`), each
  behind a PTP/IP server on loopback; the runner reaches them through the
  PTP/IP transport, as it would network cameras.  The client's process does
  only the client's work, as in the lab.
* ``in``: the cameras on the simulated USB backend inside the client's
  process, through pyusb and the USB transport; their work then competes
  with the client's for the interpreter.

The critical path per light is what the timing model alone needs: every
bracket's exposure and readout, plus the busiest bus's transfer of all its
cameras' frames — the cameras expose together and then share their buses.
A strict lower bound (any schedule) is also shown: the first bracket's
exposure and readout plus the busiest bus's transfers, or one camera's
exposures, readouts and downloads, whichever is longer.

The client's CPU time per frame is shown by phase, from the capturing
threads' own CPU clocks (``time.thread_time``): trigger and events,
transfer, integrity check, delete, write + fsync + journal; "other" is the
rest of the process (scheduling, the light controller, the main thread).
CPU time is what a loaded machine inflates least; the wall-time ratios are
pessimistic on a busy machine (the load average is printed).

    python benchmarks/bench_session.py --cameras 151 --lights 20
    python benchmarks/bench_session.py --smoke      # seconds
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.rig.camera_link import PTPCameraLink
from btfkit.rig.lights.client import LightController
from btfkit.rig.lights.link import DomeLights, channels_of_rig
from btfkit.rig.ptp.client import exposure_from_ptp, exposure_to_ptp
from btfkit.rig.session import run_session
from btfkit.rig.sim.dng import dng_bytes
from btfkit.rig.sim.light_controller import SimLightController
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.ptpip_farm import CameraFarm, StaticFrames
from btfkit.rig.sim.sensor import SensorModel
from btfkit.rig.sim.timing import TimingModel
from btfkit.rig.sim.usb_backend import SimUSBBackend

# (label, phases summed): the link's phases (LinkStats.cpu_s) and the runner's (SessionReport.cpu_s)
PHASES = (("trigger + events", ("trigger",)), ("transfer", ("transfer",)), ("integrity check", ("check",)),
          ("delete from card", ("delete",)), ("write + fsync + journal", ("write", "pair")),
          ("saturation (shortest bracket)", ("saturation",)))


def dome_rig(n_cameras: int, n_lights: int):
    """The default rig with its first camera and light repeated (poses do not matter here)."""
    rig = default_rig()
    cam, light = rig.cameras[0], rig.lights[0]
    cameras = [cam.model_copy(update={"id": f"c{i:03d}", "serial": f"BENCH{i:04d}"}) for i in range(n_cameras)]
    lights = [light.model_copy(update={"id": f"L{i:03d}", "channel": i}) for i in range(n_lights)]
    return rig.model_copy(update={"cameras": cameras, "lights": lights})


def bench_frame(size: int) -> bytes:
    """A DNG of about ``size`` bytes: a seeded mosaic below the white level, with its raw-image digest."""
    side = max(16, int(math.sqrt(size / 2)) // 2 * 2)
    sensor = SensorModel(width=side, height=side)
    rng = np.random.default_rng(0)
    mosaic = rng.integers(sensor.black_level, int(sensor.white_level * 0.9), size=(side, side), dtype=np.uint16)
    return dng_bytes(mosaic, sensor, exposure_s=1 / 30, iso=100)


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_once(where: str, rig, plan, timing: TimingModel, blob: bytes, per_bus: int, tmp: str) -> dict:
    """One session with the cameras ``where`` ("out": worker processes; "in": this process); what it measured."""
    out = Path(tmp) / f"session-{where}"
    farm = backend = None
    children0 = _children_cpu_s()
    if where == "out":
        farm = CameraFarm([c.serial for c in rig.cameras], StaticFrames(blob), timing=timing, per_link=per_bus).start()
        urls = {c.serial: farm.urls[c.serial] for c in rig.cameras}
        options = {}
    else:
        responders = [PTPResponder(lambda t, iso: blob, serial=c.serial, timing=timing) for c in rig.cameras]
        backend = SimUSBBackend(responders, timing=timing, cameras_per_bus=per_bus)
        urls = {c.serial: f"usb:{c.serial}" for c in rig.cameras}
        options = {"backend": backend}
    try:
        link_dir = Path(tmp) / f"tty-{where}"
        link_dir.mkdir()
        with SimLightController("BENCH-LC", link_dir=str(link_dir)).start() as sim_lc:
            controller = LightController(sim_lc.port, serial_number="BENCH-LC", guard=False).open()
            links = {c.id: PTPCameraLink(c.id, c.serial, urls[c.serial], transport_options=options).open()
                     for c in rig.cameras}
            try:
                load0 = os.getloadavg()[0]
                t0, c0 = time.perf_counter(), _cpu_s()
                report = run_session(rig, plan, out, links, DomeLights(controller, channels_of_rig(rig)))
                wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
                load1 = os.getloadavg()[0]
            finally:
                for link in links.values():
                    link.close()
                controller.close()
    finally:
        if farm is not None:
            farm.stop()
        if backend is not None:
            backend.close()
    frames = len(report.dataset.frames)
    phases: dict[str, float] = dict(report.cpu_s)
    for link in links.values():
        for k, v in link.stats.cpu_s.items():
            phases[k] = phases.get(k, 0.0) + v
    return {"where": where, "wall": wall, "cpu": cpu, "frames": frames, "complete": report.complete,
            "status": report.status, "phases": phases, "load": (load0, load1),
            "cameras_cpu": _children_cpu_s() - children0 if where == "out" else None}


def print_results(a, results: list[dict], critical: float, strict: float, timing, size: int, n_buses: int) -> None:
    print(f"session benchmark: {a.cameras} cameras on {n_buses} buses ({a.per_bus} per bus), {a.lights} lights, "
          f"{len(a.brackets)} brackets; sim clock ×{a.scale:g}; {size / 1e3:.0f} kB DNG objects each holding its bus "
          f"{timing.transfer_time(size) * 1e3:.0f} ms (a {a.real_mb:g} MB raw at {a.real_mbps:g} MB/s, scaled); "
          f"{os.cpu_count()} CPUs")
    names = {"out": "cameras out of process (PTP/IP)", "in": "in process (USB backend)"}
    cols = [names[r["where"]] for r in results]
    width = max(34, *(len(c) for c in cols))
    head = f"{'':<34} {'seconds':>9} {'per light':>10}" + "".join(f" {c:>{width}}" for c in cols)
    print(head)
    print("-" * len(head))
    print(f"{'critical path (timing model)':<34} {critical:>9.2f} {critical / a.lights:>10.3f}"
          + "".join(f" {'wall / this: ' + format(r['wall'] / critical, '.3f'):>{width}}" for r in results))
    print(f"{'strict lower bound (any schedule)':<34} {strict:>9.2f} {strict / a.lights:>10.3f}"
          + "".join(f" {'wall / this: ' + format(r['wall'] / strict, '.3f'):>{width}}" for r in results))
    print(f"{'session wall time, s':<34} {'':>9} {'':>10}" + "".join(f" {r['wall']:>{width}.2f}" for r in results))
    print(f"{'frames per second':<34} {'':>9} {'':>10}"
          + "".join(f" {r['frames'] / r['wall']:>{width}.0f}" for r in results))
    print(f"{'load average (start → end)':<34} {'':>9} {'':>10}"
          + "".join(f" {format(r['load'][0], '.1f') + ' → ' + format(r['load'][1], '.1f'):>{width}}" for r in results))
    print(f"client CPU per frame, ms (capturing threads' own clocks; {results[0]['frames']} frames)")
    for label, keys in PHASES:
        print(f"  {label:<32} {'':>9} {'':>10}"
              + "".join(f" {sum(r['phases'].get(k, 0.0) for k in keys) / r['frames'] * 1e3:>{width}.3f}" for r in results))
    print(f"  {'other (threads, lights, main)':<32} {'':>9} {'':>10}"
          + "".join(f" {(r['cpu'] - sum(r['phases'].values())) / r['frames'] * 1e3:>{width}.3f}" for r in results))
    print(f"  {'process total':<32} {'':>9} {'':>10}" + "".join(f" {r['cpu'] / r['frames'] * 1e3:>{width}.3f}" for r in results))
    outs = [r for r in results if r["cameras_cpu"] is not None]
    for r in outs:
        print(f"camera processes' CPU per frame (not the client's): {r['cameras_cpu'] / r['frames'] * 1e3:.3f} ms")
    if any(r["where"] == "in" for r in results):
        print("in process, the process total includes the simulated cameras and the USB backend")
    print("target: wall / critical path ≤ 1.05 with the cameras out of process")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="a seconds-long run, for CI")
    p.add_argument("--cameras", type=int, default=81)
    p.add_argument("--lights", type=int, default=81)
    p.add_argument("--per-bus", type=int, default=8, help="cameras per bus")
    p.add_argument("--brackets", type=float, nargs="+", default=[1 / 30, 1 / 500, 1 / 8000], help="exposure times, s")
    p.add_argument("--readout", type=float, default=0.15, help="real readout time per frame, s")
    p.add_argument("--real-mb", type=float, default=25.0, help="real raw file size, MB")
    p.add_argument("--real-mbps", type=float, default=35.0, help="real bus bandwidth, MB/s")
    p.add_argument("--size-kb", type=float, default=128.0, help="simulated object size, kB")
    p.add_argument("--scale", type=float, default=0.5, help="simulated seconds per real second")
    p.add_argument("--where", choices=("out", "in", "both"), default="both",
                   help="the simulated cameras in worker processes (out), in this process (in), or both, one after the other")
    a = p.parse_args(argv)
    if a.smoke:
        a.cameras, a.lights, a.per_bus, a.size_kb, a.scale = 4, 3, 2, 16.0, 0.1
    blob = bench_frame(int(a.size_kb * 1000))
    size = len(blob)
    # an object occupies its bus as long as the real file would, times the scale
    bus_time = a.real_mb / a.real_mbps * a.scale
    timing = TimingModel(exposure_scale=a.scale, readout_s=a.readout * a.scale, bus_bandwidth_Bps=size / bus_time)
    rig = dome_rig(a.cameras, a.lights)
    plan = SessionPlan(sample_id="bench", exposure=ExposureConfig(mode="fixed", brackets_s=a.brackets))

    # what the cameras will really use (ExposureTime has 0.1 ms steps)
    used = [exposure_from_ptp(exposure_to_ptp(t)) for t in a.brackets]
    per_bus = [min(a.per_bus, a.cameras - b * a.per_bus) for b in range(math.ceil(a.cameras / a.per_bus))]
    busiest = max(per_bus) * len(used) * timing.transfer_time(size)
    expose = sum(timing.capture_delay(t) for t in used)
    critical = a.lights * (expose + busiest)
    strict = a.lights * max(timing.capture_delay(used[0]) + busiest, expose + len(used) * timing.transfer_time(size))

    results = []
    with tempfile.TemporaryDirectory(prefix="btfkit-bench-session-") as tmp:
        for where in (("out", "in") if a.where == "both" else (a.where,)):
            r = run_once(where, rig, plan, timing, blob, a.per_bus, tmp)
            assert r["complete"] and r["frames"] == a.cameras * a.lights * len(used), (where, r["status"], r["frames"])
            results.append(r)
    print_results(a, results, critical, strict, timing, size, len(per_bus))
    return 0


if __name__ == "__main__":
    sys.exit(main())
