"""Outputs are not replaced by different ones without ``--force``.

A command writes its file or folder beside the target first (a temporary
name in the same folder), then compares: what is there and equal stays as
it is (a rerun with the same inputs changes nothing), what differs is
refused with a one-line error naming the path unless ``--force`` is given,
and only then is the new output moved into place.  A refusal leaves the
disk as it was.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
from pathlib import Path

from ..errors import ConfigError

__all__ = ["add_force", "refusal", "staged_file", "staged_folder", "calibration_output", "write_calibration_output",
           "same_json"]


def add_force(parser, what: str = "an output") -> None:
    """Add ``--force``: replace ``what`` when it differs from what the command writes."""
    parser.add_argument("--force", action="store_true",
                        help=f"replace {what} that is there and differs from what this command writes")


def refusal(path, why: str = "differs from what this command writes") -> ConfigError:
    return ConfigError(f"{path}: exists and {why}: --force replaces it")


def _same_bytes(a: Path, b: Path) -> bool:
    if a.stat().st_size != b.stat().st_size:
        return False
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            x, y = fa.read(1 << 20), fb.read(1 << 20)
            if x != y:
                return False
            if not x:
                return True


#: attributes of a zarr group that name one writing, not its content (a cube's ``creation_id``)
_WRITING_ATTRS = ("creation_id",)


def _same_content(a: Path, b: Path) -> bool:
    """Bytes, except a zarr metadata file: its content but the attributes that name one writing."""
    if a.name != "zarr.json":
        return _same_bytes(a, b)
    try:
        x, y = (json.loads(Path(p).read_text()) for p in (a, b))
    except (OSError, ValueError):
        return False
    for d in (x, y):
        if isinstance(d, dict) and isinstance(d.get("attributes"), dict):
            for k in _WRITING_ATTRS:
                d["attributes"].pop(k, None)
    return x == y


def same_json(a: Path, b: Path, ignore=("created",)) -> bool:
    """Whether two JSON files hold the same content but for the keys ``ignore`` at the top."""
    try:
        x, y = (json.loads(Path(p).read_text()) for p in (a, b))
    except (OSError, ValueError):
        return False
    if isinstance(x, dict) and isinstance(y, dict):
        x, y = ({k: v for k, v in d.items() if k not in ignore} for d in (x, y))
    return x == y


def _temp_beside(path: Path) -> Path:
    return path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")


@contextlib.contextmanager
def staged_file(path, force: bool, same=_same_bytes):
    """Yields a temporary path beside ``path`` (same suffix) to write; then
    keeps ``path`` when it is the same (``same(old, new)``), refuses when it
    differs and not ``force``, else moves the new file into place."""
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        yield tmp
        if path.exists():
            if path.is_dir() or not same(path, tmp):
                if not force:
                    raise refusal(path)
                if path.is_dir():
                    raise ConfigError(f"{path}: is a folder: give another output file")
            else:
                return
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _files(folder: Path) -> list[Path]:
    return sorted(p.relative_to(folder) for p in folder.rglob("*") if p.is_file())


@contextlib.contextmanager
def staged_folder(path, force: bool, whole: bool = False):
    """Yields a temporary folder beside ``path`` to write into; then:

    - ``whole=False`` (a folder of exported files): each file written that
      is already at ``path`` with other bytes is a difference; other files
      at ``path`` are left alone; new and changed files are moved in.
    - ``whole=True`` (a cube): ``path`` is the same when it holds exactly
      the files written with the same bytes (a zarr group's metadata: the
      same but for its ``creation_id``, which stays: what refers to the
      cube still does); else it is replaced whole.

    The temporary folder of ``whole=True`` is not made: the writer makes it.
    Refuses, changing nothing, when there is a difference and not ``force``."""
    path = Path(path)
    made = not path.exists()  # a folder made here goes again when the writing fails
    if whole:
        tmp = _temp_beside(path)
    else:  # the folder is made if missing (nothing is refused then); the new files are staged inside it
        if path.exists() and not path.is_dir():
            raise refusal(path, "is a file, not a folder")
        tmp = path / f".partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    if not whole:
        tmp.mkdir(parents=True)  # (a cube's writer makes its own folder)
    try:
        yield tmp
        if path.exists() and not path.is_dir():
            if not force:
                raise refusal(path, "is a file, not a folder this command writes")
            path.unlink()
        new = _files(tmp)
        if whole:
            if not path.exists():
                os.replace(tmp, path)
                return
            differs = _files(path) != new or any(not _same_content(path / f, tmp / f) for f in new)
            if differs and not force:
                raise refusal(path)
            if differs:
                old = path.with_name(f".{path.name}.old-{os.getpid()}")
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            return
        changed = [f for f in new if (path / f).exists() and not _same_bytes(path / f, tmp / f)]
        if changed and not force:
            more = f" (and {len(changed) - 1} more)" if len(changed) > 1 else ""
            raise refusal(path / changed[0], f"differs from what this command writes{more}")
        for f in new:
            if not (path / f).exists() or f in changed:
                (path / f).parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp / f, path / f)
    except BaseException:
        if made and not whole:
            shutil.rmtree(path, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def calibration_output(out, force: bool, updated=None):
    """A context yielding the temporary path to write a calibration (or
    intrinsics) JSON for ``out``, and a list it fills with the notes to
    print.  The file at ``out`` is kept when the new one holds the same
    (timestamps aside).  When ``out`` is the calibration the command
    ``updated`` (its ``--calibration``), the previous file is kept as a
    dated backup, ``NAME.YYYYmmddTHHMMSSZ.json``, and the note says so;
    another calibration at ``out`` is refused unless ``force``."""
    out = Path(out)
    in_place = updated is not None and out.exists() and Path(updated).exists() and out.samefile(updated)
    notes: list[str] = []

    @contextlib.contextmanager
    def ctx():
        tmp = _temp_beside(out)
        try:
            yield tmp, notes
            if out.exists():
                if same_json(out, tmp):
                    notes.append(f"{out}: unchanged (the same calibration)")
                    return
                if in_place:
                    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
                    backup = out.with_name(f"{out.stem}.{stamp}{out.suffix}")
                    shutil.copy2(out, backup)
                    notes.append(f"kept the previous {out.name} as {backup}")
                elif not force:
                    raise refusal(out, "holds another calibration")
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)

    return ctx()


def write_calibration_output(out, write, force: bool, updated=None) -> list[str]:
    """``write(path)`` a calibration for ``out`` as :func:`calibration_output`
    says; returns the notes (to print)."""
    with calibration_output(out, force, updated) as (tmp, notes):
        write(tmp)
    return notes
