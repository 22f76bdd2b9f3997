"""Progress display: a rich bar on a terminal, plain log lines otherwise."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager

__all__ = ["progress", "log"]

_quiet = False


def set_quiet(q: bool) -> None:
    global _quiet
    _quiet = q


def log(msg: str) -> None:
    if not _quiet:
        print(msg, file=sys.stderr, flush=True)


@contextmanager
def progress(description: str, total: int | None = None):
    """Yield ``update(done, total)``.  Terminal: rich bar with ETA; else a log
    line at most every 10 % (and at the end)."""
    if _quiet:
        yield lambda done, total=None: None
        return
    if sys.stderr.isatty():
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        with Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("ETA"), TimeRemainingColumn(), transient=False,
        ) as bar:
            task = bar.add_task(description, total=total)

            def update(done, tot=None):
                bar.update(task, completed=done, total=tot if tot is not None else total)

            yield update
        return
    t0 = time.perf_counter()
    state = {"last": -1}

    def update(done, tot=None):
        tot = tot if tot is not None else total
        if not tot:
            return
        decile = int(10 * done / tot)
        if decile > state["last"] or done == tot:
            state["last"] = decile
            el = time.perf_counter() - t0
            eta = el / done * (tot - done) if done else float("nan")
            print(f"{description}: {done}/{tot} ({100 * done / tot:.0f}%), {el:.1f} s elapsed, ETA {eta:.0f} s", file=sys.stderr, flush=True)

    yield update
