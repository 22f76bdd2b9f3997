"""``btfkit rig sim|list|selftest`` from the command line."""

import subprocess
import sys
import time

from btfkit.config import default_rig


def btfkit(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "btfkit", "--quiet", *args], capture_output=True, text=True, timeout=timeout)


def test_rig_sim_serves_every_device_and_stops():
    rig = default_rig()
    p = btfkit("rig", "sim", "--duration", "1")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    for cam in rig.cameras:
        line = next(l for l in lines if f"camera {cam.id} " in l)
        assert f"serial {cam.serial}" in line and "ptpip://127.0.0.1:" in line and "gphoto2 --port ptpip:127.0.0.1:" in line
    assert any("/ttyLC0" in l and "SIM-LC-0001" in l for l in lines)


def test_rig_list_and_selftest_on_the_simulated_dome():
    rig = default_rig()
    p = btfkit("rig", "list", "--wire", "ptpip")
    assert p.returncode == 0, p.stderr
    for cam in rig.cameras:
        assert cam.serial in p.stdout
    p = btfkit("rig", "selftest")
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.count("PASS") == len(rig.lights) + len(rig.cameras)
    assert p.stdout.strip().endswith("selftest passed")


def test_rig_list_names_a_camera_that_does_not_answer(tmp_path):
    """A rig file with a PTP/IP camera at an address where nothing listens: listed as failed, exit 1."""
    from importlib import resources

    text = resources.files("btfkit.config").joinpath("default_rig.toml").read_text()
    # the first camera becomes a real PTP/IP camera at a closed loopback port
    text = text.replace('transport = "sim"', 'transport = "ptpip"\naddress = "ptpip:127.0.0.1:9"', 1)
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    p = btfkit("rig", "list", "--rig", str(rig))
    assert p.returncode == 1
    assert "cannot connect" in p.stdout and "127.0.0.1:9" in p.stdout
