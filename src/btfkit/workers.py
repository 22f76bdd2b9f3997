"""Local worker processes that never outlive the run that started them.

Processing and fitting run their jobs in pools of forkserver processes.
Left alone, such a worker outlives its parent: killed with SIGKILL (or
SIGTERM, whose default action ends only the process it is sent to), the
parent leaves its idle workers blocked on their job queue for ever.  Two
guards stop that:

* every worker started through :func:`worker_context` watches the process
  that started it (the parent sentinel multiprocessing gives every child)
  and exits as soon as it is gone, however it died;
* while a :func:`worker_context` or :func:`stop_on_signals` is open in the
  main thread, SIGTERM and SIGINT first stop its workers, then act as
  before (SIGTERM by default becomes ``SystemExit(143)``, so ``with``
  blocks clean up on the way out: temporary folders are removed);
  :func:`process_pool` stops them too when its block ends by an exception,
  instead of waiting for the jobs still queued.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import multiprocessing.context
import os
import signal
import threading
import time
import weakref
from concurrent.futures import ProcessPoolExecutor

__all__ = ["WATCH_INTERVAL_S", "worker_context", "process_pool", "stop_workers", "stop_on_signals", "dask_client",
           "pass_on_signal"]

#: how often a worker checks that the process that started it is alive
WATCH_INTERVAL_S = 0.5

#: the live workers this process started (only the starting process fills it)
_LIVE: weakref.WeakSet = weakref.WeakSet()


def _watch(starter: int) -> None:
    """Exit this worker when the process that started it is gone."""
    parent = multiprocessing.parent_process()
    sentinel = getattr(parent, "sentinel", None)
    if sentinel is not None:
        # the read end of a pipe whose write end only the starting process
        # holds: ready when it exits, however (a zombie not yet reaped
        # included, which a signal 0 would still find)
        multiprocessing.connection.wait([sentinel])
        os._exit(1)
    while True:  # pragma: no cover - every start method of this module gives a sentinel
        time.sleep(WATCH_INTERVAL_S)
        try:
            os.kill(starter, 0)
        except OSError:
            os._exit(1)


class _GuardedProcess(multiprocessing.context.ForkServerProcess):
    """A forkserver process that exits when the process that started it dies."""

    def start(self):
        self._starter = os.getpid()
        super().start()
        _LIVE.add(self)

    def run(self):
        threading.Thread(target=_watch, args=(self._starter,), daemon=True, name="btfkit-parent-watch").start()
        super().run()


class _GuardedContext(multiprocessing.context.ForkServerContext):
    Process = _GuardedProcess


_CONTEXT = _GuardedContext()


def stop_workers(grace_s: float = 2.0) -> int:
    """Terminate every live worker this process started through
    :func:`worker_context` (SIGTERM, then SIGKILL after ``grace_s``);
    returns how many there were."""
    procs = [p for p in list(_LIVE) if p.is_alive()]
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(1.0)
    return len(procs)


_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_depth = 0
_previous: dict = {}
_state = threading.Lock()


def pass_on_signal(prev, signum, frame) -> None:
    """What the handler ``prev`` installed before ours would have done with
    ``signum``: nothing if it ignored it, call it if it is a function (e.g.
    ``signal.default_int_handler`` raises KeyboardInterrupt), else exit as
    the default action would (status 128 + signum)."""
    if prev == signal.SIG_IGN:
        return
    if callable(prev):
        prev(signum, frame)
        return
    raise SystemExit(128 + signum)


def _on_signal(signum, frame):
    stop_workers(grace_s=0.5)
    pass_on_signal(_previous.get(signum, signal.SIG_DFL), signum, frame)


@contextlib.contextmanager
def stop_on_signals():
    """While open in the main thread: SIGTERM and SIGINT first stop this
    process's workers, then act as before (SIGTERM by default raises
    ``SystemExit(143)``, so ``with`` blocks clean up on the way out).
    Nests; elsewhere than in the main thread it does nothing."""
    global _depth
    main = threading.current_thread() is threading.main_thread()
    with _state:
        if main and _depth == 0:
            for s in _SIGNALS:
                _previous[s] = signal.getsignal(s)
                signal.signal(s, _on_signal)
        _depth += main
    try:
        yield
    finally:
        with _state:
            _depth -= main
            if main and _depth == 0:
                for s, prev in _previous.items():
                    if signal.getsignal(s) is _on_signal:  # someone installed theirs on top: leave it
                        signal.signal(s, prev if prev is not None else signal.SIG_DFL)
                _previous.clear()


@contextlib.contextmanager
def worker_context(env: dict | None = None):
    """The multiprocessing context for local workers (forkserver, guarded:
    see the module docstring).  ``env``: variables set while the block runs
    where the caller has not set them (the forkserver, started with the
    first worker, inherits the environment then); the caller's environment
    is restored afterwards."""
    env = env or {}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update({k: v for k, v in env.items() if saved[k] is None})
    try:
        with stop_on_signals():
            yield _CONTEXT
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)


@contextlib.contextmanager
def process_pool(workers: int, env: dict | None = None):
    """A ``ProcessPoolExecutor`` of ``workers`` guarded processes; an
    exception (Ctrl-C, SIGTERM, a failed job) ends the block with its
    workers terminated rather than the queued jobs run."""
    with worker_context(env) as ctx:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
        try:
            yield pool
        except BaseException:
            # the pool's own processes (the stdlib keeps them by pid); their jobs are abandoned
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for p in procs:
                with contextlib.suppress(Exception):
                    p.terminate()
            raise  # the shutdown below then finds the pool broken: nothing left waits
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def dask_client(scheduler, what: str = "--scheduler"):
    """A ``distributed.Client`` for ``scheduler`` (an address such as
    "tcp://host:8786", or a Client, used as it is); one opened here is
    closed on leaving.  A scheduler that does not answer is a one-line
    :class:`~btfkit.errors.ConfigError` naming it (``what``: the option)."""
    from .errors import ConfigError

    try:
        from distributed import Client
    except ImportError:  # pragma: no cover - a dependency
        raise ConfigError(f"{what} needs dask.distributed installed") from None
    if isinstance(scheduler, Client):
        yield scheduler
        return
    try:
        client = Client(str(scheduler), timeout="30s")
    except Exception as e:
        raise ConfigError(f"{what} {scheduler!r}: cannot connect ({e})") from None
    try:
        yield client
    finally:
        client.close()
