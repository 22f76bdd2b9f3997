"""Rig benchmark: software overhead per capture and download throughput.

For 1 and for 81 simulated cameras capturing and downloading in parallel
(one thread per camera, as a session runs them), over the simulated USB
bus (pyusb backend) and over PTP/IP on loopback:

* **overhead per capture**: wall time of trigger → ObjectAdded → download
  → delete, minus the time the simulated device itself needs for it
  (exposure + readout, and on USB the bus time the timing model books for
  the object).  This is what the client, the framing and Python cost.
* **throughput**: object bytes per second of download time, against the
  simulated bus bandwidth: one camera alone, and all cameras together
  against ``buses × bandwidth`` (cameras are spread ``cameras_per_bus`` to
  a bus, as on a dome's hubs).  PTP/IP has no bandwidth model: its row
  shows what loopback TCP and the framing reach.

The baselines (device time, ideal throughput) come from the same run's
timing model, so the ratios compare like with like on any machine.

    python benchmarks/bench_rig.py            # 1 and 81 cameras, 4 MB objects
    python benchmarks/bench_rig.py --smoke    # seconds: 1 and 4 cameras, 256 kB
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import threading
import time

from btfkit.rig.ptp.client import PTPCamera
from btfkit.rig.ptp.transport import open_transport
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.timing import TimingModel


def _object(size: int) -> bytes:
    # incompressible-looking content of the size of a raw file
    block = bytes(range(256)) * 16
    return (block * (size // len(block) + 1))[:size]


def _serve_in_child(n_cameras: int, size: int, timing: TimingModel, urls_out, stop) -> None:
    """Child process: PTP/IP servers for ``n_cameras`` simulated cameras until ``stop`` is set."""
    from btfkit.rig.sim.ptpip_server import PTPIPServer

    blob = _object(size)
    servers = [PTPIPServer(PTPResponder(lambda t, iso: blob, serial=f"BENCH{i:04d}", timing=timing)).start()
               for i in range(n_cameras)]
    urls_out.put([srv.url for srv in servers])
    stop.wait()
    for srv in servers:
        srv.stop()


def _run(n_cameras: int, wire: str, size: int, captures: int, timing: TimingModel, per_bus: int, exposure_s: float):
    blob = _object(size)
    responders = [PTPResponder(lambda t, iso, b=blob: b, serial=f"BENCH{i:04d}", timing=timing) for i in range(n_cameras)]
    servers, backend, child = [], None, None
    if wire == "ptpip-proc":
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        urls_q, stop = ctx.Queue(), ctx.Event()
        child = ctx.Process(target=_serve_in_child, args=(n_cameras, size, timing, urls_q, stop), daemon=True)
        child.start()
        urls = [(url, {}) for url in urls_q.get(timeout=120)]
    elif wire == "usb":
        from btfkit.rig.sim.usb_backend import SimUSBBackend

        backend = SimUSBBackend(responders, timing=timing, cameras_per_bus=per_bus)
        urls = [(f"usb:{r.serial}", {"backend": backend}) for r in responders]
    else:
        from btfkit.rig.sim.ptpip_server import PTPIPServer

        servers = [PTPIPServer(r).start() for r in responders]
        urls = [(s.url, {}) for s in servers]
    cams = [PTPCamera(open_transport(url, **opts)) for url, opts in urls]
    for cam in cams:
        cam.open_session()
        cam.set_exposure_time(exposure_s)
    exposure_used = cams[0].get_exposure_time()
    cycle: list[float] = []
    download: list[float] = []
    windows: dict[int, list[tuple[float, float]]] = {}  # round → (start, end) of each camera's download
    lock = threading.Lock()
    barrier = threading.Barrier(n_cameras)
    errors: list[BaseException] = []

    def worker(cam: PTPCamera):
        try:
            for k in range(captures):
                barrier.wait()  # all cameras trigger together, as under one light
                t0 = time.perf_counter()
                handle, info = cam.capture(timeout=60)
                t1 = time.perf_counter()
                got = cam.get_object(handle, lambda piece: None, expected_size=info.compressed_size)
                t2 = time.perf_counter()
                cam.delete_object(handle)
                t3 = time.perf_counter()
                assert got == size
                with lock:
                    cycle.append(t3 - t0)
                    download.append(t2 - t1)
                    windows.setdefault(k, []).append((t1, t2))
        except BaseException as exc:  # reported after the join
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(c,)) for c in cams]
    t_start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t_start
    for cam in cams:
        cam.close()
    for s in servers:
        s.stop()
    if child is not None:
        stop.set()
        child.join(30)
    if errors:
        raise errors[0]
    buses = math.ceil(n_cameras / per_bus) if wire == "usb" else 0
    share = min(per_bus, n_cameras) if wire == "usb" else 1
    device_capture = timing.capture_delay(exposure_used)
    # on USB a camera's object occupies its bus for size/bw, and the cameras
    # sharing the bus download at the same time: the last one waits for all
    device_transfer = timing.transfer_time(size) * (share + 1) / 2 if wire == "usb" else 0.0
    overhead = statistics.median(cycle) - device_capture - device_transfer
    per_camera_bps = size / statistics.median(download)
    # all cameras together: a round's bytes over the span from its first
    # download's start to its last one's end
    total_bps = statistics.median(n_cameras * size / (max(e for _, e in w) - min(s for s, _ in w)) for w in windows.values())
    ideal_total = buses * timing.bus_bandwidth_Bps if wire == "usb" else float("nan")
    return {
        "wire": wire,
        "cameras": n_cameras,
        "buses": buses or "-",
        "overhead_ms": overhead * 1e3,
        "device_ms": (device_capture + device_transfer) * 1e3,
        "cam_MBps": per_camera_bps / 1e6,
        "all_MBps": total_bps / 1e6,
        "ideal_MBps": ideal_total / 1e6,
        "efficiency": total_bps / ideal_total if wire == "usb" else float("nan"),
        "wall_s": wall,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes (seconds), for CI")
    p.add_argument("--size-mb", type=float, default=4.0, help="object size in MB (default 4)")
    p.add_argument("--captures", type=int, default=3, help="captures per camera (default 3)")
    p.add_argument("--cameras", type=int, nargs="+", default=[1, 81])
    p.add_argument("--bandwidth-mbps", type=float, default=35.0, help="simulated bus bandwidth, MB/s")
    p.add_argument("--per-bus", type=int, default=4, help="cameras per USB bus")
    a = p.parse_args(argv)
    if a.smoke:
        a.size_mb, a.captures, a.cameras = 0.25, 2, [1, 4]
    size = int(a.size_mb * 1e6)
    timing = TimingModel(exposure_scale=1.0, readout_s=0.05, bus_bandwidth_Bps=a.bandwidth_mbps * 1e6)
    rows = []
    for wire in ("usb", "ptpip", "ptpip-proc"):
        for n in a.cameras:
            rows.append(_run(n, wire, size, a.captures, timing, a.per_bus, exposure_s=0.01))
    print(f"rig benchmark: {size / 1e6:.2f} MB objects, {a.captures} captures per camera, exposure 10 ms, "
          f"readout {timing.readout_s * 1e3:.0f} ms, USB bus {a.bandwidth_mbps:g} MB/s, {a.per_bus} cameras per bus")
    head = f"{'wire':<10} {'cams':>5} {'buses':>5} {'device ms':>10} {'overhead ms':>12} {'1 cam MB/s':>11} " \
           f"{'all MB/s':>9} {'ideal MB/s':>11} {'all/ideal':>10} {'wall s':>7}"
    print(head)
    # ptpip-proc: the simulated cameras run in another process, so the row shows the client alone
    print("-" * len(head))
    for r in rows:
        print(f"{r['wire']:<10} {r['cameras']:>5} {r['buses']!s:>5} {r['device_ms']:>10.1f} {r['overhead_ms']:>12.1f} "
              f"{r['cam_MBps']:>11.1f} {r['all_MBps']:>9.1f} {r['ideal_MBps']:>11.1f} {r['efficiency']:>10.2f} {r['wall_s']:>7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
