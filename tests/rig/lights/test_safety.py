"""Lights go all-off however the program ends: SIGTERM and SIGINT of a child
process (the simulator in this process sees every channel off), a plain exit
without close, and signal handlers put back as they were."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from btfkit.rig.lights.client import LightController

from .conftest import TIMEOUT_S

CHILD = textwrap.dedent("""
    import signal, sys, time
    # Ctrl-C raises KeyboardInterrupt, as in a program started from a
    # terminal (a process started in the background inherits SIGINT ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from btfkit.rig.lights.client import LightController
    port, how = sys.argv[1], sys.argv[2]
    lc = LightController(port, timeout_s=0.5, keepalive=False)
    if how == "with":
        with lc:
            lc.set_level(3, 700); lc.set_level(9, 1000)
            print("on", flush=True)
            time.sleep(30)
    else:
        lc.open()
        lc.set_level(3, 700); lc.set_level(9, 1000)
        print("on", flush=True)
        if how == "sleep":
            time.sleep(30)
        else:
            sys.stdin.readline()  # exit when the parent has seen the lights on
""")


def run_child(sim, how, signum=None):
    child = subprocess.Popen([sys.executable, "-c", CHILD, sim.port, how], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline() == "on\n", child.stderr.read()
        assert sim.levels == {3: 700, 9: 1000}
        if signum is not None:
            child.send_signal(signum)
        else:
            child.stdin.write("\n")
            child.stdin.flush()
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return child.returncode


@pytest.mark.parametrize("how", ["with", "sleep"])
def test_sigterm_of_child_turns_lights_off(sim, how):
    assert run_child(sim, how, signal.SIGTERM) == 128 + signal.SIGTERM
    assert sim.levels == {}


def test_sigint_of_child_turns_lights_off(sim):
    assert run_child(sim, "with", signal.SIGINT) != 0  # KeyboardInterrupt
    assert sim.levels == {}


def test_exit_without_close_turns_lights_off(sim):
    assert run_child(sim, "exit") == 0
    assert sim.levels == {}


def test_sigkill_is_left_to_the_watchdog(tmp_path):
    from btfkit.rig.sim.light_controller import SimLightController
    from .test_client import wait_for

    with SimLightController(watchdog_s=0.3) as sim:
        run_child(sim, "sleep", signal.SIGKILL)
        assert sim.levels == {3: 700, 9: 1000}  # nobody could switch them off ...
        assert wait_for(lambda: sim.levels == {}) and sim.watchdog_trips == 1  # ... but the watchdog did


def test_sigint_in_process_turns_lights_off_and_restores_handlers(sim):
    def mine(signum, frame):
        raise RuntimeError("the program's own SIGTERM handler")

    old_term = signal.signal(signal.SIGTERM, mine)
    # Ctrl-C raises KeyboardInterrupt, as under a terminal (a test runner
    # started in the background inherits SIGINT ignored)
    outer_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    old_int = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(KeyboardInterrupt):
            with LightController(sim.port, timeout_s=TIMEOUT_S, keepalive=False) as lc:
                assert signal.getsignal(signal.SIGTERM) != mine
                lc.set_level(4, 400)
                os.kill(os.getpid(), signal.SIGINT)
        assert sim.levels == {}
        assert signal.getsignal(signal.SIGTERM) is mine and signal.getsignal(signal.SIGINT) is old_int
        with pytest.raises(RuntimeError, match="own SIGTERM handler"):
            with LightController(sim.port, timeout_s=TIMEOUT_S, keepalive=False) as lc:
                lc.set_level(4, 400)
                os.kill(os.getpid(), signal.SIGTERM)  # the previous handler still runs
        assert sim.levels == {}
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, outer_int)
