"""The capture dataset: one folder per session.

::

    SESSION/
      manifest.json    what the session is and every frame it holds (atomic rewrite)
      journal.jsonl    append-only log of events, one JSON object per line (fsynced):
                       frame, pair_done (a camera has every bracket under a light),
                       pair_reset, light_on/light_off, session_start/resume/end …
      calibration.json the rig's current calibration, copied at capture start (optional;
                       the manifest's ``calibration`` says where it came from)
      sim-truth/calibration.json  the simulator's exact calibration (simulated rigs only;
                       for scoring against the truth, never for processing)
      raw/<camera>/<light>_b<k>.dng

Each frame in the manifest records its file (relative, POSIX), sha256, size
in bytes, camera id and serial number, light id, exposure time (s), ISO and
bracket index.  A frame is listed only after its file is complete on disk,
so a manifest never names a file that is missing or partial.

``saturated_pairs`` lists the (camera, light) pairs whose shortest exposure
still left more of the sample region saturated than the plan allows
(camera, light, fraction, shortest_s, stop): :meth:`Dataset.warnings`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from ..errors import DataError
from .atomic import atomic_write_bytes, atomic_write_json

__all__ = ["DATASET_FORMAT", "DATASET_VERSION", "Frame", "Dataset", "create_dataset", "open_dataset", "sha256_file",
           "file_problem"]

DATASET_FORMAT = "btfkit-dataset"
DATASET_VERSION = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def sha256_file(path, bufsize: int = 1 << 20) -> str:
    """The sha256 of a file's bytes, read in blocks.

    Parameters
    ----------
    path : path
    bufsize : int
        Bytes read at a time.

    Returns
    -------
    str
        Hex digest.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def file_problem(path, size: int, sha256: str) -> str | None:
    """Why the file at ``path`` is not the one a manifest lists.

    Parameters
    ----------
    path : path
    size : int
        The listed size in bytes.
    sha256 : str
        The listed hex digest.

    Returns
    -------
    str or None
        Missing, another size or other bytes; None if it is the file.
    """
    path = Path(path)
    try:
        if not path.is_file():
            return "missing"
        actual = path.stat().st_size
        if actual != size:
            return f"size {actual} bytes, manifest says {size}"
        if sha256_file(path) != sha256:
            return "sha256 differs from the manifest (corrupt)"
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    return None


@dataclass(frozen=True)
class Frame:
    file: str
    sha256: str
    size: int
    camera: str
    serial: str
    light: str
    exposure_s: float
    iso: int
    bracket: int
    captured_at: str = ""

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.camera, self.light, self.bracket)


_FRAME_FIELDS = {f for f in Frame.__dataclass_fields__}


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _relative_file(v) -> str | None:
    """Why ``v`` is not a file path inside the dataset (None if it is)."""
    if not isinstance(v, str) or not v:
        return "expected a non-empty string"
    if "\0" in v or "\\" in v:
        return "a NUL or backslash in the path"
    p = PurePosixPath(v)
    if p.is_absolute() or re.match(r"^[A-Za-z]:", v):
        return "an absolute path (frames are named relative to the dataset folder)"
    if ".." in p.parts:
        return "a '..' path leads outside the dataset folder"
    return None


_FRAME_CHECKS = {
    "file": _relative_file,
    "sha256": lambda v: None if isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v) else "expected 64 hex digits",
    "size": lambda v: None if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1 << 48 else
    "expected a byte count",
    "camera": lambda v: None if isinstance(v, str) and v else "expected a non-empty string",
    "serial": lambda v: None if isinstance(v, str) else "expected a string",
    "light": lambda v: None if isinstance(v, str) and v else "expected a non-empty string",
    "exposure_s": lambda v: None if _number(v) and math.isfinite(v) and 0 < v <= 1e6 else
    "expected a finite exposure time > 0 s",
    "iso": lambda v: None if _number(v) and math.isfinite(v) and 0 < v <= 1e7 else "expected a finite ISO > 0",
    "bracket": lambda v: None if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1000 else
    "expected an integer bracket index 0 … 999",
    "captured_at": lambda v: None if isinstance(v, str) else "expected a string",
}


class Dataset:
    """An open capture dataset (writing methods may be called from several threads)."""

    def __init__(self, path: Path, manifest: dict):
        self.path = Path(path)
        self.manifest = manifest
        self._lock = threading.RLock()
        self._commit_lock = threading.Lock()  # one manifest rewrite at a time
        self._jlock = threading.Lock()  # appends to the journal
        self._jcond = threading.Condition()  # its group fsync
        self._jfile: BinaryIO | None = None
        self._jwritten = self._jsynced = 0
        self._jsyncing = False
        self._last_commit = 0.0
        self.max_frame_size = 0  # the largest frame listed, in bytes
        self._frames: dict[tuple[str, str, int], Frame] = {}
        self._by_pair: dict[tuple[str, str], dict[int, Frame]] = {}
        self._duplicates: list[Frame] = []  # repeated keys in a damaged manifest, for verify()
        self._records: dict[Frame, dict] = {}  # manifest entries of listed frames (see _frame_records)
        for i, f in enumerate(manifest.get("frames", [])):
            self._put(self._frame(i, f), duplicates=self._duplicates)
        self._saturated: dict[tuple[str, str], dict] = {
            (e["camera"], e["light"]): dict(e) for e in manifest.get("saturated_pairs", [])
            if isinstance(e, dict) and {"camera", "light"} <= e.keys()}
        self._pairs_done: dict[tuple[str, str], int] = {}
        for i, entry in enumerate(manifest.get("pairs_done", [])):
            if not (isinstance(entry, list) and len(entry) == 3 and isinstance(entry[0], str)
                    and isinstance(entry[1], str) and isinstance(entry[2], int) and not isinstance(entry[2], bool)):
                raise DataError(f"{self.path / 'manifest.json'}: pairs_done[{i}]: expected [camera, light, brackets]")
            self._pairs_done[(entry[0], entry[1])] = entry[2]

    def _put(self, frame: Frame, duplicates: list | None = None) -> None:
        if duplicates is not None and frame.key in self._frames:
            duplicates.append(frame)
        self._frames[frame.key] = frame
        self._by_pair.setdefault((frame.camera, frame.light), {})[frame.bracket] = frame
        self.max_frame_size = max(self.max_frame_size, frame.size)

    @property
    def frames(self) -> list[Frame]:
        """Every frame, in the order first written."""
        return list(self._frames.values())

    def _frame(self, i, f, where: str | None = None) -> Frame:
        where = where or f"{self.path / 'manifest.json'}: frames[{i}]"
        if not isinstance(f, dict):
            raise DataError(f"{where}: expected an object, got {type(f).__name__}")
        if not _FRAME_FIELDS - {"captured_at"} <= f.keys():
            missing = sorted(_FRAME_FIELDS - {"captured_at"} - f.keys())
            raise DataError(f"{where}: missing {', '.join(missing)}")
        for key in _FRAME_FIELDS:
            if key in f:
                problem = _FRAME_CHECKS[key](f[key])
                if problem:
                    raise DataError(f"{where}.{key}: {problem} (got {f[key]!r})"[:400])
        return Frame(**{k: f[k] for k in _FRAME_FIELDS if k in f})

    # -- reading -----------------------------------------------------------
    @property
    def session_id(self) -> str:
        return self.manifest["session_id"]

    @property
    def rig(self) -> dict:
        return self.manifest.get("rig", {})

    def frame_path(self, frame: Frame) -> Path:
        return self.path / frame.file

    def frames_for(self, camera: str, light: str) -> list[Frame]:
        """All brackets of one (camera, light), in bracket order."""
        brackets = self._by_pair.get((camera, light), {})
        return [brackets[b] for b in sorted(brackets)]

    def verify(self) -> list[str]:
        """Check every file against the manifest; return one line per problem."""
        problems = [
            f"{f.file}: duplicate frame for camera {f.camera}, light {f.light}, bracket {f.bracket}" for f in self._duplicates
        ]
        for f in self.frames:
            problem = file_problem(self.frame_path(f), f.size, f.sha256)
            if problem:
                problems.append(f"{f.file}: {problem}")
        for camera, light in self.planned_pairs():
            if (camera, light) not in self._pairs_done:
                have = len(self._by_pair.get((camera, light), {}))
                problems.append(f"camera {camera} under light {light}: not captured"
                                + (f" completely ({have} frame(s) of an unfinished bracket set)" if have else ""))
        return problems

    @property
    def saturated_pairs(self) -> dict[tuple[str, str], dict]:
        """{(camera, light): {fraction, shortest_s, stop}} of the finished pairs left saturated."""
        return {k: v for k, v in self._saturated.items() if k in self._pairs_done}

    def warnings(self) -> list[str]:
        """One line per finished pair whose shortest exposure left the sample region saturated."""
        out = []
        for (camera, light), e in self.saturated_pairs.items():
            frac, t = e.get("fraction"), e.get("shortest_s")
            out.append(f"camera {camera} under light {light}: "
                       + (f"{100 * frac:.2f} % of the sample region saturated" if isinstance(frac, (int, float))
                          else "sample region saturated")
                       + (f" at the shortest exposure taken, {1e3 * t:.2f} ms" if isinstance(t, (int, float)) else "")
                       + (f" ({e['stop']})" if e.get("stop") else ""))
        return out

    def planned_pairs(self) -> list[tuple[str, str]]:
        """(camera, light) pairs the session's plan asks for, light by light (empty without a plan)."""
        plan, rig = self.manifest.get("plan") or {}, self.rig
        if not plan or not rig:
            return []
        cams = [c["id"] for c in rig.get("cameras", [])] if plan.get("cameras", "all") == "all" else plan["cameras"]
        lights = [l["id"] for l in rig.get("lights", [])] if plan.get("lights", "all") == "all" else plan["lights"]
        return [(c, l) for l in lights for c in cams]

    # -- writing -----------------------------------------------------------
    def journal(self, event: str, **fields) -> None:
        """Append one event to journal.jsonl; return once it is on disk (fsynced).

        Group commit: lines are appended under a short lock, and one fsync
        makes every line written so far durable, so threads journaling at
        the same time share fsyncs instead of queueing for one each.
        """
        line = (json.dumps({"t": _now(), "event": event, **fields}, sort_keys=False) + "\n").encode("utf-8")
        with self._jlock:
            if self._jfile is None:
                self._jfile = open(self.path / "journal.jsonl", "ab")
            self._jfile.write(line)
            self._jfile.flush()
            self._jwritten += 1
            mine = self._jwritten
            fd = self._jfile.fileno()
        with self._jcond:
            while self._jsynced < mine:
                if self._jsyncing:
                    self._jcond.wait()
                    continue
                self._jsyncing = True
                with self._jlock:
                    target = self._jwritten  # every line flushed so far
                self._jcond.release()
                try:
                    os.fsync(fd)
                finally:
                    self._jcond.acquire()
                    self._jsyncing = False
                    self._jcond.notify_all()
                self._jsynced = max(self._jsynced, target)

    def close(self) -> None:
        """Close the journal file (reopened by the next :meth:`journal`)."""
        with self._jlock:
            if self._jfile is not None:
                self._jfile.close()
                self._jfile = None

    def add_frame(
        self, data: bytes, *, camera: str, serial: str, light: str, exposure_s: float, iso: int, bracket: int, ext: str = "dng"
    ) -> Frame:
        """Write a frame's bytes atomically, journal it and list it (manifest
        is rewritten by :meth:`commit`)."""
        rel = f"raw/{camera}/{light}_b{bracket}.{ext}"
        atomic_write_bytes(self.path / rel, data)
        frame = Frame(
            file=rel,
            sha256=hashlib.sha256(data).hexdigest(),
            size=len(data),
            camera=camera,
            serial=serial,
            light=light,
            exposure_s=float(exposure_s),
            iso=int(iso),
            bracket=int(bracket),
            captured_at=_now(),
        )
        with self._lock:
            self._put(frame)  # a re-take of the same (camera, light, bracket) replaces it
        self.journal("frame", **asdict(frame))
        return frame

    # -- pairs and resume ---------------------------------------------------
    def mark_pair_done(self, camera: str, light: str, brackets: int, *, saturated: dict | None = None) -> None:
        """Journal that (camera, light) has all its frames; :meth:`commit` lists it.

        ``saturated``: {fraction, shortest_s, stop} when its shortest
        exposure left too much of the sample saturated (``saturated_pairs``)."""
        with self._lock:
            self._pairs_done[(camera, light)] = int(brackets)
            if saturated is not None:
                self._saturated[(camera, light)] = {"camera": camera, "light": light, **saturated}
            else:
                self._saturated.pop((camera, light), None)
        self.journal("pair_done", camera=camera, light=light, brackets=int(brackets),
                     **({"saturated": saturated} if saturated is not None else {}))

    @property
    def pairs_done(self) -> dict[tuple[str, str], int]:
        """{(camera, light): number of brackets} of every finished pair."""
        return dict(self._pairs_done)

    def drop_pair(self, camera: str, light: str) -> list[str]:
        """Forget an unfinished pair's frames and delete its files (listed or not): it is taken again."""
        with self._lock:
            self._pairs_done.pop((camera, light), None)
            brackets = self._by_pair.pop((camera, light), {})
            for frame in brackets.values():
                self._frames.pop(frame.key, None)
            removed = []
            folder = self.path / "raw" / camera
            for p in sorted(folder.glob(f"{light}_b*.*")) if folder.is_dir() else []:
                if p.name[len(light) + 2 :].split(".")[0].isdigit():
                    p.unlink()
                    removed.append(p.relative_to(self.path).as_posix())
            if removed or brackets:
                self.journal("pair_reset", camera=camera, light=light, removed=removed)
            return removed

    def recover(self) -> list[str]:
        """Make the dataset consistent after a crash; returns what was repaired.

        The journal (appended and fsynced per event) is the record: frames and
        finished pairs it lists are merged into the manifest's; a torn last
        line (a kill during its write) is cut off; frames whose file is
        missing or does not match its sha256 are dropped, and so is the
        'done' mark of their pair; leftover temporary files are removed.
        """
        notes: list[str] = []
        jpath = self.path / "journal.jsonl"
        self.close()
        entries: list[tuple[int, dict]] = []
        if jpath.exists():
            raw = jpath.read_bytes()
            end = raw.rfind(b"\n") + 1
            if end != len(raw):
                notes.append(f"journal.jsonl: cut a torn last line of {len(raw) - end} bytes")
                with open(jpath, "r+b") as f:
                    f.truncate(end)
                    os.fsync(f.fileno())
            for n, line in enumerate(raw[:end].splitlines(), 1):
                try:
                    e = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
                    raise DataError(f"{jpath}: line {n} is not JSON (the journal is damaged)") from None
                _check_journal_entry(jpath, n, e)
                entries.append((n, e))
        with self._lock:
            for n, e in entries:
                kind = e.get("event")
                if kind == "frame":
                    self._put(self._frame(0, {k: e[k] for k in _FRAME_FIELDS if k in e}, f"{jpath}: line {n}"))
                elif kind == "pair_done":
                    self._pairs_done[(e["camera"], e["light"])] = int(e["brackets"])
                    if isinstance(e.get("saturated"), dict):
                        self._saturated[(e["camera"], e["light"])] = {"camera": e["camera"], "light": e["light"],
                                                                      **e["saturated"]}
                    else:
                        self._saturated.pop((e["camera"], e["light"]), None)
                elif kind == "pair_reset":
                    self._pairs_done.pop((e["camera"], e["light"]), None)
                    for frame in self._by_pair.pop((e["camera"], e["light"]), {}).values():
                        self._frames.pop(frame.key, None)
            for frame in list(self._frames.values()):
                p = self.frame_path(frame)
                if not p.is_file() or p.stat().st_size != frame.size or sha256_file(p) != frame.sha256:
                    notes.append(f"{frame.file}: missing or damaged, will be taken again")
                    self._frames.pop(frame.key, None)
                    self._by_pair.get((frame.camera, frame.light), {}).pop(frame.bracket, None)
                    self._pairs_done.pop((frame.camera, frame.light), None)
            for pair, n in list(self._pairs_done.items()):
                if len(self._by_pair.get(pair, {})) != n:
                    self._pairs_done.pop(pair)
            for tmp in (self.path).rglob(".*.tmp"):
                tmp.unlink()
                notes.append(f"{tmp.relative_to(self.path).as_posix()}: removed an unfinished write")
            self.commit()
        return notes

    def _frame_records(self) -> list[dict]:
        """The frames as manifest entries (a fresh dict each).  A frame's entry
        is made once and kept while the frame is listed (frames are
        immutable), so a rewrite of a long session's manifest does not hold
        the writers for a conversion of every frame again."""
        cache = self._records
        records: dict[Frame, dict] = {}
        for f in self._frames.values():
            r = cache.get(f)
            records[f] = r if r is not None else asdict(f)
        self._records = records
        return [dict(r) for r in records.values()]

    def commit(self, *, min_interval_s: float = 0.0, **manifest_fields) -> None:
        """Rewrite manifest.json atomically with the current frame list.

        ``min_interval_s``: skip the rewrite if the last one was more recent
        (the journal already holds everything; resume merges it in), so a
        long session does not rewrite a growing manifest after every light.
        """
        if min_interval_s and not manifest_fields and time.monotonic() - self._last_commit < min_interval_s:
            return
        with self._commit_lock:
            with self._lock:  # a snapshot; writers wait only for this, not for the file
                self._last_commit = time.monotonic()
                self.manifest.update(manifest_fields)
                self.manifest["frames"] = self._frame_records()
                self.manifest["pairs_done"] = [[c, l, n] for (c, l), n in self._pairs_done.items()]
                self.manifest["saturated_pairs"] = [dict(v) for k, v in self._saturated.items() if k in self._pairs_done]
                self.manifest["updated"] = _now()
                snapshot = dict(self.manifest)
            atomic_write_json(self.path / "manifest.json", snapshot)


def create_dataset(path, *, session_id: str, sample_id: str, rig: dict, plan: dict | None = None, notes: str = "") -> Dataset:
    """Create a new, empty dataset folder (manifest and journal).

    Parameters
    ----------
    path : path
        Must not hold a dataset already.
    session_id, sample_id : str
    rig : dict
        The rig configuration as recorded.
    plan : dict, optional
        The session plan as recorded.
    notes : str

    Returns
    -------
    Dataset

    Raises
    ------
    DataError
        When a dataset already exists there (nothing is touched).
    """
    path = Path(path)
    if (path / "manifest.json").exists():
        raise DataError(f"{path}: a dataset already exists here (refusing to overwrite it)")
    (path / "raw").mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "session_id": session_id,
        "sample_id": sample_id,
        "notes": notes,
        "created": _now(),
        "rig": rig,
        "plan": plan or {},
        "frames": [],
    }
    ds = Dataset(path, manifest)
    ds.commit()
    ds.journal("created", session_id=session_id)
    return ds


def _check_journal_entry(jpath: Path, n: int, e) -> None:
    """A journal line has the fields its event is replayed from, of their types."""
    if not isinstance(e, dict):
        raise DataError(f"{jpath}: line {n}: expected an object, got {type(e).__name__}")
    if e.get("event") in ("pair_done", "pair_reset"):
        for key in ("camera", "light"):
            if not isinstance(e.get(key), str):
                raise DataError(f"{jpath}: line {n}: {key}: expected a string, got {e.get(key)!r}"[:300])
    if e.get("event") == "pair_done":
        b = e.get("brackets")
        if isinstance(b, bool) or not isinstance(b, int) or not 0 <= b < 1000:
            raise DataError(f"{jpath}: line {n}: brackets: expected an integer 0 … 999, got {b!r}"[:300])


def _check_plan_and_rig(mpath: Path, manifest: dict) -> None:
    """The parts of ``plan``, ``rig`` and ``saturated_pairs`` the dataset reads
    (ids of cameras and lights) have the types it reads them as."""
    def ids(where, items):
        if not isinstance(items, list) or not all(isinstance(x, dict) and isinstance(x.get("id"), str) for x in items):
            raise DataError(f"{mpath}: {where}: expected a list of objects with a string 'id'")

    rig = manifest.get("rig") or {}
    for key in ("cameras", "lights"):
        if key in rig:
            ids(f"rig.{key}", rig[key])
    plan = manifest.get("plan")
    if plan is not None and not isinstance(plan, dict):
        raise DataError(f"{mpath}: plan: expected an object, got {type(plan).__name__}")
    for key in ("cameras", "lights"):
        value = (plan or {}).get(key, "all")
        if value != "all" and not (isinstance(value, list) and all(isinstance(x, str) for x in value)):
            raise DataError(f"{mpath}: plan.{key}: expected \"all\" or a list of ids")
    sat = manifest.get("saturated_pairs", [])
    if not isinstance(sat, list) or not all(
            isinstance(e, dict) and isinstance(e.get("camera"), str) and isinstance(e.get("light"), str) for e in sat):
        raise DataError(f"{mpath}: saturated_pairs: expected a list of objects with string 'camera' and 'light'")


def open_dataset(path) -> Dataset:
    """Open a dataset folder and validate its manifest.

    Parameters
    ----------
    path : path

    Returns
    -------
    Dataset

    Raises
    ------
    DataError
        One line naming the file and key: no folder, no manifest, bad JSON,
        another format or version, a missing or mistyped key.
    """
    path = Path(path)
    mpath = path / "manifest.json"
    if not path.is_dir():
        raise DataError(f"{path}: no such dataset folder")
    if not mpath.is_file():
        raise DataError(f"{mpath}: missing (not a btfkit dataset?)")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DataError(f"{mpath}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{mpath}: not UTF-8 (byte {e.start})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise DataError(f"{mpath}: format is not {DATASET_FORMAT!r}")
    if manifest.get("version") != DATASET_VERSION:
        raise DataError(f"{mpath}: version {manifest.get('version')!r} not supported (expected {DATASET_VERSION})")
    for key in ("session_id", "frames"):
        if key not in manifest:
            raise DataError(f"{mpath}: missing key {key!r}")
    for key, kind in (("session_id", str), ("frames", list), ("pairs_done", list), ("rig", dict)):
        if key in manifest and not isinstance(manifest[key], kind):
            raise DataError(f"{mpath}: {key}: expected {'a string' if kind is str else 'a list' if kind is list else 'an object'}, "
                            f"got {type(manifest[key]).__name__}")
    _check_plan_and_rig(mpath, manifest)
    return Dataset(path, manifest)
