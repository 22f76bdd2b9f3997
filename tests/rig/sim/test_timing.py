"""The simulated cameras' timing model: exposure + readout, and bus bandwidth shared per USB bus."""

import math
import random
import threading
import time

import pytest

from btfkit.errors import ConfigError
from btfkit.rig.ptp.client import PTPCamera
from btfkit.rig.ptp.codes import DevicePropCode
from btfkit.rig.ptp.transport import open_transport
from btfkit.rig.ptp import usb as _usb_transport  # noqa: F401  (registers usb:)
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.timing import HIGH_SPEED_BULK_BPS, TimingModel, USBBus
from btfkit.rig.sim.usb_backend import SimUSBBackend

TIMEOUT = 10.0


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def test_model_values_and_validation():
    model = TimingModel()
    assert (model.readout_s, model.bus_bandwidth_Bps, model.exposure_scale) == (0.1, HIGH_SPEED_BULK_BPS, 1.0)
    assert model.capture_delay(1 / 60) == pytest.approx(1 / 60 + 0.1, abs=1e-12)
    assert model.transfer_time(35_000_000) == pytest.approx(1.0)
    fast = TimingModel.instant()
    assert fast.capture_delay(30.0) == 0.0 and fast.transfer_time(1 << 30) == 0.0
    for bad in (dict(readout_s=-1.0), dict(readout_s=math.nan), dict(exposure_scale=math.inf),
                dict(bus_bandwidth_Bps=0.0), dict(bus_bandwidth_Bps=math.nan)):
        with pytest.raises(ConfigError, match="TimingModel"):
            TimingModel(**bad)


def test_bus_books_slots_in_request_order():
    clock = FakeClock()
    bus = USBBus(1, bandwidth_Bps=1000.0, clock=clock, interleave_bytes=0)  # every transfer queues
    assert bus.reserve(500) == (500, 0.5)
    assert bus.reserve(500) == (500, 1.0)  # queued behind the first: two users, half the rate each
    clock.t = 2.0
    assert bus.reserve(100) == (100, pytest.approx(2.1))  # an idle bus starts now
    # a transfer that would run past its deadline books only the whole packets that fit
    booked, end = bus.reserve(5000, deadline=3.0, packet=100)
    assert (booked, end) == (900, pytest.approx(3.0))
    booked, end = bus.reserve(5000, deadline=3.5, packet=512)
    assert booked == 0 and end == pytest.approx(3.0)  # 0.5 s would hold 500 bytes: not one packet
    assert bus.bytes_moved == 2000


def test_short_transfers_interleave_with_queued_bulk_data():
    """A command or response (≤ interleave_bytes) goes out beside the queued bulk
    transfers and delays them by its own time, as microframe scheduling does."""
    clock = FakeClock()
    bus = USBBus(1, bandwidth_Bps=1000.0, clock=clock, interleave_bytes=64)
    assert bus.reserve(500) == (500, 0.5)
    assert bus.reserve(32) == (32, pytest.approx(0.032))  # not behind the 500 bytes
    assert bus.reserve(500) == (500, pytest.approx(1.032))  # the queued slot moved back by 32 bytes' time
    clock.t = 5.0
    assert bus.reserve(32) == (32, pytest.approx(5.032))  # an idle bus: the same
    assert bus.reserve(100) == (100, pytest.approx(5.1))  # and the idle bus was not booked by it
    assert bus.bytes_moved == 1164


def test_unlimited_bus_never_waits():
    clock = FakeClock(5.0)
    bus = USBBus(1, bandwidth_Bps=math.inf, clock=clock)
    assert bus.reserve(1 << 30) == (1 << 30, 5.0)
    assert bus.reserve(1, deadline=0.0) == (1, 5.0)


def test_object_appears_after_exposure_and_readout():
    timing = TimingModel(exposure_scale=1.0, readout_s=0.05, bus_bandwidth_Bps=math.inf)
    responder = PTPResponder(lambda e, i: b"\0" * 1000, serial="T0")
    backend = SimUSBBackend([responder], timing=timing)
    assert responder.timing is timing  # the backend shares its model with its cameras
    with PTPCamera(open_transport("usb:T0", backend=backend), timeout=TIMEOUT) as cam:
        cam.open_session()
        cam.set_device_prop_value(DevicePropCode.EXPOSURE_TIME, 1000)  # 0.1 s
        start = time.monotonic()
        cam.capture(timeout=TIMEOUT)
        elapsed = time.monotonic() - start
    # a lower bound the model guarantees (the worker sleeps that long); no upper bound on wall-clock time
    assert elapsed >= timing.capture_delay(0.1)


def parallel_download_time(backend, serials):
    """Seconds from a common start until every camera in ``serials`` has downloaded its frame."""
    cams = {s: PTPCamera(open_transport(f"usb:{s}", backend=backend), timeout=TIMEOUT) for s in serials}
    frames = {}
    for serial, cam in cams.items():
        cam.open_session()
        frames[serial] = cam.capture(timeout=TIMEOUT)
    barrier = threading.Barrier(len(cams) + 1)
    got = {}

    def download(serial):
        barrier.wait()
        handle, info = frames[serial]
        got[serial] = cams[serial].download(handle, info)

    threads = [threading.Thread(target=download, args=(s,)) for s in serials]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.monotonic()
    for t in threads:
        t.join(TIMEOUT)
    elapsed = time.monotonic() - start
    for serial, cam in cams.items():
        assert got[serial] == backend.camera(serial).responder.rendered[-1]
        cam.close()
    return elapsed


def test_cameras_share_their_bus_and_not_other_buses():
    n, size, bandwidth = 3, 150_000, 1e6  # 0.15 s of bus time per frame
    bus_time = size / bandwidth
    timing = TimingModel(exposure_scale=0.0, readout_s=0.0, bus_bandwidth_Bps=bandwidth)

    def backend(per_bus):
        responders = [PTPResponder(lambda e, i, k=k: random.Random(k).randbytes(size), serial=f"B{k}")
                      for k in range(n)]
        return SimUSBBackend(responders, cameras_per_bus=per_bus, timing=timing)

    one_bus = backend(per_bus=n)
    single = parallel_download_time(one_bus, ["B0"])
    shared = parallel_download_time(one_bus, [f"B{k}" for k in range(n)])
    separate = parallel_download_time(backend(per_bus=1), [f"B{k}" for k in range(n)])

    # Hard bounds of the model: one bus cannot move n frames faster than n · bus_time
    assert single >= bus_time and shared >= n * bus_time and separate >= bus_time
    # With o the per-download overhead (milliseconds here, well below bus_time):
    # single = bus_time + o, shared = n·bus_time + o, separate = bus_time + o.  For o <= bus_time
    # shared / single >= (n + 1) / 2 and separate / shared <= 2 / n.
    assert shared / single >= (n + 1) / 2
    assert separate / shared <= 2 / n
