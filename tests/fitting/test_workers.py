"""Local worker pools never outlive their run: an exception ends the pool
with its jobs abandoned, not run to the end, and workers exit when the
process that started them dies, even before it is reaped."""

import concurrent.futures
import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil
import pytest

from btfkit.workers import process_pool


def test_an_exception_ends_the_pool_without_running_its_queued_jobs():
    with pytest.raises(KeyboardInterrupt):
        with process_pool(2) as pool:
            futures = [pool.submit(time.sleep, 60) for _ in range(4)]
            pids = list(pool._processes)
            raise KeyboardInterrupt
    for fut in futures:
        assert fut.done()
        assert fut.cancelled() or isinstance(fut.exception(), concurrent.futures.process.BrokenProcessPool)
    assert not any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE for p in pids)


_PARENT = textwrap.dedent("""
    import time
    from btfkit.workers import process_pool
    with process_pool(2) as pool:
        futures = [pool.submit(time.sleep, 600) for _ in range(2)]
        time.sleep(0.5)
        print(" ".join(str(p) for p in pool._processes), flush=True)
        time.sleep(600)
""")


def _alive(pids):
    out = []
    for p in pids:
        try:
            if psutil.Process(p).status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def test_workers_exit_when_their_parent_is_killed_even_before_it_is_reaped():
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    pids = [int(p) for p in parent.stdout.readline().split()]
    assert len(pids) == 2 and _alive(pids) == pids
    os.kill(parent.pid, signal.SIGKILL)
    # the parent stays a zombie (not waited for) while the workers go
    deadline = time.monotonic() + 30
    while _alive(pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert psutil.Process(parent.pid).status() == psutil.STATUS_ZOMBIE
    assert _alive(pids) == []
    parent.wait()
