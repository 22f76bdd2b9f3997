"""Atomic file and folder writes: temp name beside the target, fsync, rename;
one writer per output folder.

A reader (or a crash) never sees a half-written file under the final name,
and an existing file is replaced only once the new one is complete.

:func:`exclusive_lock` holds an advisory lock (``flock``) on a lock file
beside an output folder for as long as it is written: a second writer is
refused with a one-line error naming the holder.  The kernel releases the
lock when its holder dies, however it dies, so a lock never goes stale; and
temporary folders and files beside the output that the lock's previous
holders left behind (killed mid-write) are removed by the next holder.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

from ..errors import DataError

# mkstemp creates files 0600; a finished file gets what open() would give it.
# The umask is read once, at import (reading it means setting it).
_UMASK = os.umask(0o022)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_directory", "fsync_dir",
           "LockedError", "exclusive_lock", "lock_path", "stale_temporaries"]


def fsync_dir(path) -> None:
    """fsync a directory so that a rename inside it is durable.

    Parameters
    ----------
    path : path
        The directory.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; on success fsync it and rename it onto ``path``.

    On an error (any exception, KeyboardInterrupt included) the temporary
    file is removed and ``path`` is left untouched.

    Parameters
    ----------
    path : path
        The file to write; its folder is made if missing.
    suffix : str, optional
        The temporary name's extension, for writers that choose the format by
        name (default: that of ``path``).

    Yields
    ------
    Path
        The temporary file to write.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> with atomic_path(out) as tmp:
    ...     _ = tmp.write_text("done")
    >>> out.read_text(), sorted(p.name for p in out.parent.iterdir())
    ('done', ['a.txt'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=(suffix if suffix is not None else path.suffix) + ".tmp", dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`).

    Parameters
    ----------
    path : path
    data : bytes
    """
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, UTF-8 encoded.

    Parameters
    ----------
    path : path
    text : str
    """
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, obj) -> None:
    """Write ``obj`` to ``path`` atomically as indented JSON.

    Parameters
    ----------
    path : path
    obj : JSON-serialisable
        NaN and infinities are refused (``ValueError``): JSON has neither.
    """
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


@contextlib.contextmanager
def atomic_directory(path):
    """Yield a temporary folder beside ``path``; on success replace ``path`` with it.

    An existing folder at ``path`` is moved aside first and removed only
    after the rename succeeded; on an error the temporary folder is removed
    and ``path`` is left as it was.

    Parameters
    ----------
    path : path
        The folder to write.

    Yields
    ------
    Path
        The temporary folder to fill.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        for root, _dirs, files in os.walk(tmp):
            for name in files:
                with open(os.path.join(root, name), "rb") as f:
                    os.fsync(f.fileno())
            fsync_dir(root)
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
        fsync_dir(path.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --- one writer per output ---------------------------------------------------------


class LockedError(DataError):
    """Another process (or thread) is writing the same output."""


def lock_path(path) -> Path:
    """The lock file of output ``path``: ``.NAME.lock`` beside it.

    Beside, not inside: a cube folder is replaced whole by its rename.

    Parameters
    ----------
    path : path

    Returns
    -------
    Path

    Examples
    --------
    >>> lock_path("/data/cube.zarr").as_posix()
    '/data/.cube.zarr.lock'
    """
    path = Path(path)
    return path.parent / f".{path.name}.lock"


def stale_temporaries(path) -> list[Path]:
    """Temporary files and folders of ``path`` beside it (:func:`atomic_path`, :func:`atomic_directory`).

    Only meaningful while holding its lock, when whoever made them is gone.

    Parameters
    ----------
    path : path

    Returns
    -------
    list of Path
    """
    path = Path(path)
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}."
    return sorted(p for p in path.parent.iterdir()
                  if p.name.startswith(prefix) and (p.name.endswith(".tmp") or p.name[len(prefix):].startswith("old-")))


#: locks this process holds: lock file → [fd, depth, thread ident]
_HELD: dict[str, list] = {}
_HELD_GUARD = threading.Lock()


def _holder(lock: Path) -> str:
    try:
        info = json.loads(lock.read_text())
        cmd = " ".join(str(info.get("command", "?")).split())
        return f"pid {info.get('pid', '?')} on {info.get('host', '?')} ({info.get('what', '?')}, `{cmd[:200]}`)"
    except (OSError, ValueError, AttributeError):
        return "a process that has not yet said who it is"


def _acquire(lock: Path, folder: Path, what: str) -> int:
    """An fd holding the flock of ``lock`` (which still names that file)."""
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666 & ~_UMASK)
        except OSError as e:
            raise DataError(f"{folder}: cannot create its lock file {lock} ({e.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockedError(f"{folder}: is being written by {_holder(lock)}; wait for it to finish "
                              f"(lock {lock})") from None
        except BaseException:
            os.close(fd)
            raise
        # the holder before us removes the file as it lets go: make sure we
        # locked the file that the name still gives, or try again
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def exclusive_lock(path, what: str, *, log=None):
    """Hold the exclusive lock of output ``path`` (a folder or file) while the block runs.

    The same thread may nest.  Stale temporaries beside ``path`` are removed
    and reported.

    Parameters
    ----------
    path : path
        The output the lock guards (:func:`lock_path`).
    what : str
        What is written, in the error a second writer gets.
    log : callable, optional
        ``log(message)`` for the removed temporaries (default:
        :func:`btfkit.progress.log`).

    Raises
    ------
    LockedError
        At once, when another process or thread holds the lock.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = lock_path(path)
    key = str(lock.resolve())
    me = threading.get_ident()
    with _HELD_GUARD:
        held = _HELD.get(key)
        if held is not None:
            if held[2] != me:
                raise LockedError(f"{path}: is being written by another thread of this process (pid {os.getpid()}, "
                                  f"{what})")
            held[1] += 1
    if held is not None:
        try:
            yield path
        finally:
            with _HELD_GUARD:
                held[1] -= 1
        return
    fd = _acquire(lock, path, what)
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "what": what,
                "command": " ".join(sys.argv) or sys.executable, "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        with contextlib.suppress(OSError):  # who holds it is for the message only: a full disk does not stop us
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        with _HELD_GUARD:
            _HELD[key] = [fd, 1, me]
        stale = stale_temporaries(path)
        if stale:
            for p in stale:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
            if log is None:
                from ..progress import log
            log(f"btfkit: removed {len(stale)} unfinished temporary item(s) of {path} left by an interrupted run: "
                + ", ".join(p.name for p in stale[:3]) + (" …" if len(stale) > 3 else ""))
        yield path
    finally:
        with _HELD_GUARD:
            _HELD.pop(key, None)
        with contextlib.suppress(OSError):
            os.unlink(lock)  # while still locked (see _acquire)
        os.close(fd)
