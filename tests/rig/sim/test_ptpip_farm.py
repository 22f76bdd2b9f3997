"""Simulated cameras in worker processes, reached over PTP/IP, a link's bandwidth shared by its cameras."""

import os
import threading
import time

import numpy as np

from btfkit.rig.camera_link import PTPCameraLink
from btfkit.rig.sim.dng import dng_bytes
from btfkit.rig.sim.ptpip_farm import CameraFarm, StaticFrames
from btfkit.rig.sim.sensor import SensorModel
from btfkit.rig.sim.timing import TimingModel


def test_cameras_in_other_processes_share_their_links_bandwidth():
    sensor = SensorModel(width=96, height=64)
    mosaic = np.random.default_rng(0).integers(600, 12000, (64, 96)).astype(np.uint16)
    blob = dng_bytes(mosaic, sensor, exposure_s=0.01, iso=100)
    transfer = 0.4  # seconds one object holds its link
    timing = TimingModel(exposure_scale=0.0, readout_s=0.0, bus_bandwidth_Bps=len(blob) / transfer)
    serials = ["F1", "F2", "F3"]
    with CameraFarm(serials, StaticFrames(blob), timing=timing, per_link=2) as farm:
        assert len(farm.pids) == 2 and os.getpid() not in farm.pids
        assert all(farm.urls[s].startswith("ptpip://127.0.0.1:") for s in serials)
        links = {s: PTPCameraLink(s.lower(), s, farm.urls[s], timeout_s=10, capture_timeout_s=10).open()
                 for s in serials}
        try:
            done = {}

            def shoot(s):
                t0 = time.monotonic()
                shot = links[s].capture(0.01, 100)
                done[s] = (time.monotonic() - t0, shot)

            threads = [threading.Thread(target=shoot, args=(s,)) for s in serials]
            for th in threads:
                th.start()
            for th in threads:
                th.join(30)
        finally:
            for link in links.values():
                link.close()
    for s in serials:
        seconds, shot = done[s]
        assert shot.data == blob and shot.check.digest_checked  # the default frame check ran
    # F1 and F2 share the first link: the second of them waits for the first's object
    shared = sorted(done[s][0] for s in ("F1", "F2"))
    assert shared[1] >= 2 * transfer * 0.95
    assert done["F3"][0] >= transfer * 0.95  # alone on its link: one object's time
