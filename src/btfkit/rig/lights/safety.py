"""Run a clean-up action however the program ends: normal exit, an
uncaught exception, SIGTERM or SIGINT.

The signal handlers do not run the action themselves: the main thread may be
in the middle of talking to the device when the signal lands, so the handler
turns the signal into an exception (``SystemExit(128 + signum)`` for a
default-action signal, the previous Python handler's own behaviour
otherwise, ``KeyboardInterrupt`` for SIGINT by default).  The exception
unwinds through ``with`` blocks, whose exits clean up, and ``atexit`` runs
the action if nothing did.  SIGKILL and power loss cannot be caught: for
those the device's watchdog switches the lights off.
"""

from __future__ import annotations

import atexit
import signal
import sys
import threading
from typing import Callable

__all__ = ["ExitGuard"]


class ExitGuard:
    """Calls ``action`` once at interpreter exit; turns ``signals`` into
    exceptions while installed; ``uninstall`` puts the previous handlers back."""

    def __init__(self, action: Callable[[], None], signals=(signal.SIGTERM, signal.SIGINT)):
        self.action = action
        self.signals = tuple(signals)
        self._previous: dict[int, object] = {}
        self._installed = False

    def install(self) -> None:
        if self._installed:
            return
        atexit.register(self._at_exit)
        # signal.signal only works in the main thread; elsewhere atexit and the
        # device watchdog still cover us.
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._previous[s] = signal.getsignal(s)
                signal.signal(s, self._on_signal)
        self._installed = True

    def uninstall(self) -> None:
        if not self._installed:
            return
        atexit.unregister(self._at_exit)
        if threading.current_thread() is threading.main_thread():
            for s, prev in self._previous.items():
                if signal.getsignal(s) == self._on_signal:  # someone installed theirs on top: leave it
                    signal.signal(s, prev if prev is not None else signal.SIG_DFL)
        self._previous.clear()
        self._installed = False

    def _on_signal(self, signum, frame) -> None:
        from ...workers import pass_on_signal

        pass_on_signal(self._previous.get(signum, signal.SIG_DFL), signum, frame)

    def _at_exit(self) -> None:
        try:
            self.action()
        except Exception as e:  # noqa: BLE001 - at exit there is no one left to raise to
            print(f"btfkit: clean-up at exit failed: {e}", file=sys.stderr)
