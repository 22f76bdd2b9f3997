"""Fit a whole cube tile by tile: local cores or a Dask cluster, resumable.

Pass 1 fits each chunk-aligned tile of texels (all directions, one chunk
read) with :func:`modes.fit_tile_samples` and returns its parameter maps
and, when a residual is wanted, the sketch of its residual matrix
(:mod:`residual`).  Every finished tile is saved under ``FIT/tiles/``
before the next is collected, so an interrupted run resumes: a rerun with
the same options and cube loads the saved tiles and fits only the rest.
Pass 2 merges the sketches into the shared residual basis H, chooses its
rank, and solves each tile's coefficients s.  The maps are then assembled
and written with :func:`btfkit.store.fit.write_fit`, with a report.

A job is (cube path, tile, options) and depends on nothing else, so local
processes and Dask workers (processes or threads) compute the same numbers:
the results do not depend on where or in which order tiles run.  Dask
workers must see the cube under the same path (a shared file system).

One writer, known inputs.  The fit folder is locked for the whole run
(:func:`btfkit.store.atomic.exclusive_lock`): a second fit into it is
refused.  ``tiles/manifest.json`` records the full options and the cube's
identity (path, shape, creation id, a hash of its attributes and
direction tables); each tile file records the manifest's hash and a hash
of the cube chunks (stored bytes) it was fitted from.  A resumed run
reuses a tile only when both match, so a cube rebuilt at the same path,
a chunk rewritten in place, or other options refit (and say so), never mix.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import itertools
import json
import os
import shutil
import threading
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..geometry import mean_directions
from ..reflectance import LafortuneParams
from ..progress import log
from ..store.atomic import atomic_path, atomic_write_json, exclusive_lock
from ..store.cube import BtfCube, open_cube
from ..store.fit import FitResult, write_fit
from ..workers import process_pool, stop_on_signals, worker_context
from . import residual as res
from .batched import n_direction_groups
from .modes import fit_tile_samples
from .options import FitOptions, FitStatus
from .samples import cube_tile_samples
from .selection import choose_residual_rank

__all__ = ["fit_tile", "fit_cube", "other_fit", "TILES_DIR", "worker_cube", "fit_worker_context", "run_jobs",
           "forget_opened_cubes", "OpenedCubes", "SubtractedBasis"]

TILES_DIR = "tiles"
#: rows of each tile's residual sketch beyond the largest rank asked for
_SKETCH_MARGIN = 4
_MAP_KEYS = ("rho_d", "rho_s", "lobe_c", "lobe_n", "rmse", "rel_rmse", "n_lobes", "isotropic", "status",
             "criterion", "n_valid", "n_evals")


class OpenedCubes:
    """The cubes one worker process holds open, keyed by path and the stamp
    of their metadata files: a worker fits many tiles of one cube, and
    opening reads its direction tables whole.  A cube is opened again when
    its metadata files changed (a cube written anew).  The worker's threads
    share it (a lock guards the table); at most ``keep`` cubes stay open
    (the fits of a few cubes may share a threaded worker)."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._cubes: dict = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(path: Path) -> tuple:
        stamp = []
        for name in ("zarr.json", "data/zarr.json", "view_dirs/zarr.json", "light_dirs/zarr.json"):
            with contextlib.suppress(OSError):
                st = os.stat(path / name)
                stamp.append((st.st_ino, st.st_mtime_ns, st.st_size))
        return str(path), tuple(stamp)

    def get(self, path) -> BtfCube:
        """The cube at ``path``, opened once (again if its metadata changed)."""
        path = Path(path)
        key = self._key(path)
        with self._lock:
            cube = self._cubes.get(key)
        if cube is None:
            cube = open_cube(path)  # (a missing cube: open_cube says so)
            with self._lock:
                stale = [k for k in self._cubes if k[0] == key[0]]
                oldest = list(self._cubes)[:max(0, len(self._cubes) + 1 - self.keep)]
                for k in stale + oldest:
                    self._cubes.pop(k, None)
                self._cubes[key] = cube
        return cube

    def forget(self) -> None:
        """Drop every cube held."""
        with self._lock:
            self._cubes.clear()


#: this process's cubes, as a worker (each worker process has its own)
_WORKER_CUBES = OpenedCubes()


def forget_opened_cubes() -> None:
    """Drop the cubes :func:`worker_cube` holds open in this process (after
    a job runner's work, so that no cube stays held), and the basis
    :class:`SubtractedBasis` holds."""
    _WORKER_CUBES.forget()
    _WORKER_BASIS.forget()


def worker_cube(path) -> BtfCube:
    """The cube at ``path``, opened once per worker process (:class:`OpenedCubes`).
    Safe from several threads: each gets the cube its path names."""
    return _WORKER_CUBES.get(path)


def _read_samples(cube: BtfCube, tile, options: FitOptions | None = None):
    """The tile's samples; with ``options`` whose passes group directions,
    their columns sorted by group (see ``samples.cube_tile_samples``)."""
    r0, r1, c0, c1 = tile
    values, mask, wi, wr = cube.read_tile(r0, r1, c0, c1)
    if options is not None and options.holdout:
        from .factorize import holdout_split

        split = holdout_split(cube.n_views, cube.n_lights, options.holdout, options.holdout_seed)
        mask = np.where(split.train_pairs()[:, :, None, None], mask, np.maximum(mask, 1 << 7)).astype(np.uint8)
    if options is not None and options.subtract_basis:
        values = values - _basis_table(options, cube, tile)
    groups = None if options is None else n_direction_groups(options, values.shape[0] * values.shape[1])
    return cube_tile_samples(values, mask, wi, wr, cos_included=cube.cos_included, n_groups=groups)


class SubtractedBasis:
    """The basis of ``FitOptions.subtract_basis`` one worker process last
    read, keyed by its path and the stamp of its metadata file: every tile
    of a fit subtracts the same basis.  One entry, replaced whole under a
    lock (the worker's threads share it); read again when the fit changed."""

    def __init__(self):
        self._held = None
        self._lock = threading.Lock()

    def get(self, path: Path):
        """The basis of the fit at ``path`` (a ``ConfigError`` when it has none)."""
        from ..store.fit import read_fit

        path = Path(path)
        st = os.stat(path / "params.zarr" / "zarr.json")
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        with self._lock:
            held = self._held
        if held is not None and held[0] == path and held[1] == stamp:
            return held[2]
        basis = read_fit(path).basis
        if basis is None:
            raise ConfigError(f"{path}: FitOptions.subtract_basis names a fit without a basis")
        with self._lock:
            self._held = (path, stamp, basis)
        return basis

    def forget(self) -> None:
        """Drop the basis held."""
        with self._lock:
            self._held = None


#: this process's subtracted basis, as a worker (each worker process has its own)
_WORKER_BASIS = SubtractedBasis()


def _basis_table(options: FitOptions, cube: BtfCube, tile) -> np.ndarray:
    """The basis of ``options.subtract_basis`` at the tile's fitted pairs,
    (V, L, tr, tc, C) with zeros at held-out pairs (masked in the fit)."""
    from ..reflectance.basis import table_values
    from .factorize import holdout_split

    path = Path(options.subtract_basis)
    basis = _WORKER_BASIS.get(path)
    split = holdout_split(cube.n_views, cube.n_lights, options.holdout, options.holdout_seed)
    if basis.h[0].shape[2:] != (len(split.train_views), len(split.train_lights)):
        raise ConfigError(f"{path}: its basis is over {basis.h[0].shape[2:]} directions, the fitted pairs of "
                          f"{cube.path} are {len(split.train_views)} × {len(split.train_lights)}")
    r0, r1, c0, c1 = tile
    out = np.zeros((cube.n_views, cube.n_lights, r1 - r0, c1 - c0, cube.data.shape[-1]), np.float32)
    out[np.ix_(split.views, split.lights)] = table_values(basis[r0:r1, c0:c1])
    return out


def _wants_residual(options: FitOptions) -> bool:
    return options.residual_rank is None or options.residual_rank > 0


def _sketch_rank(options: FitOptions) -> int:
    k = options.residual_max_rank if options.residual_rank is None else options.residual_rank
    return k + _SKETCH_MARGIN


#: mallopt parameters of glibc's malloc.h
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
#: freed memory at the top of the heap the allocator keeps for the next tile
_KEEP_FREED = 1 << 30
_ALLOCATOR_SET = False


def keep_freed_memory() -> None:
    """Have glibc's allocator reuse freed memory for a tile's large arrays,
    once per process: by default an array over 32 MiB is a fresh mapping
    whose pages the kernel zeroes on first touch, and for a tile of all
    81×81 directions that costs several times the arithmetic on the arrays
    (mallopt: no mapping per allocation, no trimming below ``_KEEP_FREED``).
    Nothing changes where the C library has no ``mallopt``."""
    global _ALLOCATOR_SET
    if _ALLOCATOR_SET:
        return
    _ALLOCATOR_SET = True
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    if mallopt(_M_TRIM_THRESHOLD, _KEEP_FREED):
        mallopt(_M_MMAP_MAX, 0)


def fit_tile(args) -> dict:
    """Pass 1 of one tile: (cube path, (r0, r1, c0, c1), options) → arrays."""
    keep_freed_memory()
    path, tile, options = args
    cube = worker_cube(path)
    source = tile_source(cube, tile)  # before the read: what is fitted is no older than this
    samples = _read_samples(cube, tile, options)
    fit = fit_tile_samples(samples, options)
    tr, tc = samples.shape
    p = fit.params
    out = {
        "tile": np.array(tile),
        "source": np.array(source),
        "rho_d": p.rho_d.reshape(tr, tc, -1),
        "rho_s": p.rho_s.reshape(tr, tc, -1),
        "lobe_c": p.lobe_c.reshape(tr, tc, -1, 3),
        "lobe_n": p.lobe_n.reshape(tr, tc, -1),
        "rmse": fit.rmse.reshape(tr, tc),
        "rel_rmse": fit.rel_rmse.reshape(tr, tc),
        "n_lobes": fit.n_lobes.reshape(tr, tc),
        "isotropic": fit.isotropic.reshape(tr, tc),
        "status": fit.status.reshape(tr, tc),
        "criterion": fit.criterion.reshape(tr, tc),
        "n_valid": fit.n_valid.reshape(tr, tc),
        "n_evals": fit.n_evals.reshape(tr, tc),
    }
    valid = samples.valid
    n_values = np.count_nonzero(valid, axis=1) * samples.n_channels
    out["sum_sq"] = np.array(float(np.sum(samples.rms**2 * n_values)))  # Σ y² over valid values
    out["n_values"] = np.array(int(np.count_nonzero(valid)) * samples.n_channels)
    if _wants_residual(options):
        r = res.residual_matrix(p, samples)
        out["rss0"] = np.array(float(np.sum(r * r)))
        out["sketch"] = res.tile_sketch(r, _sketch_rank(options))
    return out


def _residual_tile(args) -> dict:
    """Pass 2 of one tile: coefficients s on H and the final rmse."""
    path, tile, params, h = args
    cube = worker_cube(path)
    samples = _read_samples(cube, tile)
    r = res.residual_matrix(params, samples)
    valid = samples.valid
    s = res.residual_coefficients(r, valid, h, samples.n_channels)
    left = r.reshape(samples.n_texels, samples.n_channels, -1) - np.einsum("tck,kd->tcd", s, h) * valid[:, None, :]
    n = np.maximum(np.count_nonzero(valid, axis=1) * samples.n_channels, 1)
    rmse = np.sqrt(np.einsum("tcd,tcd->t", left, left) / n)
    rms = np.sqrt(np.einsum("tdc,tdc->t", samples.y, samples.y * valid[..., None]) / n)
    rel = np.where(rms > 0, rmse / np.where(rms > 0, rms, 1.0), 0.0)
    tr, tc = samples.shape
    return {"tile": np.array(tile), "s": s.reshape(tr, tc, samples.n_channels, -1), "rmse": rmse.reshape(tr, tc),
            "rel_rmse": rel.reshape(tr, tc)}


# --- resumable tile store ----------------------------------------------------------

#: the tile store's layout; other versions are not resumed
_STORE_VERSION = 2
#: what a tile file must hold (besides the residual's, when one is wanted)
_TILE_KEYS = ("tile", "source", "manifest", "sum_sq", "n_values") + _MAP_KEYS


def _digest() -> "hashlib.blake2b":
    return hashlib.blake2b(digest_size=16)


def _chunk_file(cube: BtfCube, name: str, coords) -> Path:
    array = getattr(cube, name)
    return Path(cube.path) / name / array.metadata.encode_chunk_key(tuple(int(c) for c in coords))


def tile_source(cube: BtfCube, tile) -> str:
    """A hash of the stored bytes of the ``data`` and ``mask`` chunks that
    hold ``tile``: equal only when the tile's values and mask are the same
    bytes (a chunk not stored, all fill value, hashes as absent)."""
    r0, r1, c0, c1 = tile
    h = _digest()
    for name in ("data", "mask"):
        array = getattr(cube, name)
        grid = [range(-(-n // c)) for n, c in zip(array.shape, array.chunks)]
        t_r, t_c = array.chunks[2], array.chunks[3]
        grid[2], grid[3] = range(r0 // t_r, -(-r1 // t_r)), range(c0 // t_c, -(-c1 // t_c))
        for coords in itertools.product(*grid):
            path = _chunk_file(cube, name, coords)
            h.update(f"{name}{coords}".encode())
            try:
                h.update(path.read_bytes())
            except FileNotFoundError:
                h.update(b"absent")
            except OSError as e:
                raise DataError(f"{path}: cannot read a chunk of {cube.path} ({e.strerror})") from None
    return h.hexdigest()


def cube_identity(cube: BtfCube) -> dict:
    """What makes a cube this cube for a fit, besides its chunks: path,
    shape, tile, creation id, and hashes of its attributes and direction
    tables."""
    attrs = _digest()
    attrs.update(json.dumps(cube.attrs, sort_keys=True, default=str).encode())
    dirs = _digest()
    for d in (cube.view_dirs, cube.light_dirs):
        dirs.update(np.ascontiguousarray(d, np.float32).data)
    return {"path": str(Path(cube.path).resolve()), "shape": list(cube.shape), "tile": cube.tile,
            "creation_id": cube.attrs.get("creation_id"), "attrs": attrs.hexdigest(), "directions": dirs.hexdigest()}


def _basis_identity(options: FitOptions):
    if not options.subtract_basis:
        return None
    h = _digest()
    h.update((Path(options.subtract_basis) / "params.zarr" / "zarr.json").read_bytes())
    return h.hexdigest()


def _tile_file(folder: Path, tile) -> Path:
    return folder / f"tile_r{tile[0]}_c{tile[2]}.npz"


def _why_other(old: dict, new: dict) -> str:
    """Why a tile store made for ``old`` cannot be resumed for ``new``."""
    if old.get("version") != new["version"]:
        return f"tile store version {old.get('version')!r}"
    oc, nc = old.get("cube") or {}, new["cube"]
    if oc.get("path") != nc["path"]:
        return f"made from another cube ({oc.get('path')})"
    if oc.get("creation_id") != nc["creation_id"]:
        return f"the cube was rebuilt since (creation id {oc.get('creation_id')} → {nc['creation_id']})"
    if oc != nc:
        changed = [k for k in nc if oc.get(k) != nc[k]]
        return f"the cube changed since ({', '.join(changed)})"
    oo, no = old.get("options") or {}, new["options"]
    if oo != no:
        changed = [f"{k} {oo.get(k)!r} → {no[k]!r}" for k in no if oo.get(k) != no[k]]
        return "made with other options (" + ", ".join(changed[:4]) + (", …" if len(changed) > 4 else "") + ")"
    return "made for another basis"


def _remove_temporaries(folder: Path) -> int:
    """Remove the unfinished temporary files and folders (``.*.tmp``) in
    ``folder``, left by a killed run (the caller holds the fit's lock)."""
    n = 0
    if folder.is_dir():
        for p in folder.glob(".*.tmp"):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            n += 1
    return n


def _store_identity(cube: BtfCube, options: FitOptions) -> dict:
    ident = {"version": _STORE_VERSION, "fingerprint": options.fingerprint(), "options": options.to_dict(),
             "cube": cube_identity(cube), "subtract_basis": _basis_identity(options)}
    return json.loads(json.dumps(ident))  # as it reads back (tuples as lists)


def other_fit(out, cube: BtfCube, options: FitOptions) -> str | None:
    """Why the finished fit at ``out`` is not this fit of ``cube`` with
    ``options`` (another cube, a rebuilt one, other options), or None when
    there is none or it is the same (a rerun then resumes it)."""
    out = Path(out)
    if not (out / "params.zarr").exists():
        return None
    try:
        old = json.loads((out / TILES_DIR / "manifest.json").read_text())
    except (OSError, ValueError):
        return "it records no inputs"
    new = _store_identity(cube, options)
    return None if old == new else _why_other(old, new)


def _open_tile_store(out: Path, cube: BtfCube, options: FitOptions, say=log) -> tuple[Path, str]:
    """``FIT/tiles/`` for this cube and these options, and its manifest's
    hash (which every tile saved into it records); a store made for other
    options or another cube is removed, and ``say`` tells why."""
    folder = out / TILES_DIR
    ident = _store_identity(cube, options)
    manifest = folder / "manifest.json"
    if folder.exists():
        try:
            old = json.loads(manifest.read_text())
        except FileNotFoundError:
            old = None
        except (OSError, ValueError) as e:
            old = {"version": f"unreadable ({e})"}
        if old != ident:
            if old is not None and any(folder.glob("tile_*.npz")):
                say(f"btfkit: {folder}: {_why_other(old, ident) if isinstance(old, dict) else 'not a tile manifest'}: "
                    "refitting every tile")
            shutil.rmtree(folder)
    if _remove_temporaries(folder):
        say(f"btfkit: {folder}: removed unfinished tile files of an interrupted run")
    folder.mkdir(parents=True, exist_ok=True)
    if not manifest.exists():
        atomic_write_json(manifest, ident)
    h = _digest()
    h.update(json.dumps(ident, sort_keys=True).encode())
    return folder, h.hexdigest()


def _save_tile(folder: Path, data: dict) -> None:
    with atomic_path(_tile_file(folder, data["tile"])) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **data)


def _load_tile(folder: Path, tile, manifest: str | None = None, source: str | None = None, *,
               residual: bool = False, say=log) -> dict | None:
    """The saved tile, or None when there is none to reuse: absent (silent);
    unreadable or incomplete, or saved from other inputs (``manifest`` /
    ``source`` hashes differ; one line through ``say`` naming the tile and
    why).  An error that is not about the file's own bytes (permissions,
    I/O, memory) is raised (OSError as a one-line :class:`DataError`)."""
    path = _tile_file(folder, tile)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        return None
    except (zipfile.BadZipFile, EOFError, ValueError, KeyError, zlib.error) as e:  # its bytes: truncated, garbled
        say(f"btfkit: {path}: damaged ({type(e).__name__}: {e}): refitting the tile")
        return None
    except OSError as e:  # not its bytes but reading them (permissions, a folder, I/O): not for a refit to hide
        raise DataError(f"{path}: cannot read the saved tile ({e.strerror or e})") from None
    need = _TILE_KEYS + (("rss0", "sketch") if residual else ())
    missing = [k for k in need if k not in data]
    if missing:
        say(f"btfkit: {path}: incomplete (no {', '.join(missing)}): refitting the tile")
        return None
    if [int(v) for v in data["tile"]] != [int(v) for v in tile]:
        say(f"btfkit: {path}: holds tile {data['tile'].tolist()}, not {list(tile)}: refitting the tile")
        return None
    if manifest is not None and str(data["manifest"]) != manifest:
        say(f"btfkit: {path}: saved for other options or another cube: refitting the tile")
        return None
    if source is not None and str(data["source"]) != source:
        say(f"btfkit: {path}: the cube's chunks of this tile changed since it was fitted: refitting the tile")
        return None
    return data


# --- schedulers -------------------------------------------------------------------------

#: BLAS thread counts of the local worker processes: one process per core
#: already, and BLAS threads woken for the solver's many small products cost
#: more than the products (OpenBLAS threads dot products over 10⁴ long)
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def fit_worker_context():
    """The multiprocessing context of local workers, with ``_WORKER_ENV``
    set while they start (the forkserver inherits the environment when it
    starts) and the caller's environment restored afterwards; its workers
    end with the process that started them (:mod:`btfkit.workers`)."""
    return worker_context(_WORKER_ENV)


def run_jobs(func, jobs, workers, scheduler):
    """Yield func(job) results as they complete (any order)."""
    if not jobs:
        return
    if scheduler is not None:
        from distributed import as_completed

        from ..workers import dask_client

        with dask_client(scheduler) as client:
            futures = client.map(func, jobs, pure=False)
            for fut in as_completed(futures):
                yield fut.result()
        return
    workers = workers or os.cpu_count() or 1
    if workers > 1 and len(jobs) > 1:
        with process_pool(min(workers, len(jobs)), _WORKER_ENV) as pool:
            yield from pool.map(func, jobs)
    else:
        yield from map(func, jobs)


def _disk_full(out: Path, exc: OSError):
    return DataError(f"{out}: cannot write the fit: {exc.strerror}; free some space and run the same command "
                     "again (finished tiles are kept)")


# --- the cube --------------------------------------------------------------------------


def fit_cube(cube: BtfCube | str, out_path, options: FitOptions | None = None, *, workers: int | None = None,
             mode: str | None = None, scheduler=None, progress=None, report: bool = True) -> FitResult:
    """Fit every texel of ``cube``; write ``out_path`` and return the result.

    Tiles are saved as they finish, so a rerun into the same folder resumes.

    Parameters
    ----------
    cube : BtfCube or path
    out_path : path
        The fit folder.
    options : FitOptions, optional
        Default: its defaults (balanced, one lobe, the cube's cos θ_i convention).
    workers : int, optional
        Local processes (default: all cores).
    mode : str, optional
        Overrides ``options.mode``.
    scheduler : str or distributed.Client, optional
        A Dask scheduler address ("tcp://host:8786") or a client: the tiles
        run there instead.
    progress : callable, optional
        ``progress(done_tiles, total_tiles)`` after each tile (resumed tiles
        count as done at once).
    report : bool
        Write ``report.md`` and its figures.

    Returns
    -------
    FitResult
    """
    t_start = time.perf_counter()
    if not isinstance(cube, BtfCube):
        cube = open_cube(cube)
    options = options or FitOptions(cos_included=cube.cos_included)
    if mode is not None:
        options = options.replace(mode=mode)
    if options.cos_included != cube.cos_included:
        raise ConfigError(
            f"FitOptions.cos_included={options.cos_included} but cube {cube.path} has cos_included={cube.cos_included}"
        )
    out = Path(out_path)
    try:
        with exclusive_lock(out, "fit"), stop_on_signals():
            return _fit_cube(cube, out, options, workers, scheduler, progress, report, t_start)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            raise _disk_full(out, e) from None
        raise


def _fit_cube(cube, out, options, workers, scheduler, progress, report, t_start) -> FitResult:
    if _remove_temporaries(out):
        log(f"btfkit: {out}: removed unfinished files of an interrupted run")
    folder, manifest = _open_tile_store(out, cube, options)
    tiles = [tuple(int(v) for v in t) for t in cube.tiles()]
    done: dict = {}
    wants = _wants_residual(options)
    if any(folder.glob("tile_*.npz")):
        for t in tiles:
            if _tile_file(folder, t).exists():
                data = _load_tile(folder, t, manifest, tile_source(cube, t), residual=wants)
                if data is not None:
                    done[t] = data
    resumed = len(done)
    if progress:
        progress(len(done), len(tiles))
    jobs = [(str(cube.path), t, options) for t in tiles if t not in done]
    for data in run_jobs(fit_tile, jobs, workers, scheduler):
        t = tuple(int(v) for v in data["tile"])
        data["manifest"] = np.array(manifest)
        _save_tile(folder, data)
        done[t] = data
        if progress:
            progress(len(done), len(tiles))
    forget_opened_cubes()  # tiles fitted in this process (one worker) leave no cube held
    maps = _assemble(cube, tiles, done, options)
    h = s = None
    sing = np.zeros(0)
    rank = 0
    lobe_rel = maps["rel_rmse"].copy()
    if _wants_residual(options):
        sing, basis = res.merge_sketches([done[t]["sketch"] for t in tiles], _sketch_rank(options))
        rss0 = sum(float(done[t]["rss0"]) for t in tiles)
        n_values = sum(int(done[t]["n_values"]) for t in tiles)
        rms = np.sqrt(sum(float(done[t]["sum_sq"]) for t in tiles) / max(n_values, 1))
        rank = choose_residual_rank(options, sing, rss0, n_values, cube.rows * cube.cols * cube.data.shape[-1],
                                    cube.n_views * cube.n_lights, rms)
        if rank:
            h = basis[:rank]
            s = np.zeros((cube.rows, cube.cols, cube.data.shape[-1], rank))
            rjobs = [(str(cube.path), t, _tile_params(maps, t), h) for t in tiles]
            for data in run_jobs(_residual_tile, rjobs, workers, scheduler):
                r0, r1, c0, c1 = (int(v) for v in data["tile"])
                s[r0:r1, c0:c1] = data["s"]
                maps["rmse"][r0:r1, c0:c1] = data["rmse"]
                maps["rel_rmse"][r0:r1, c0:c1] = data["rel_rmse"]
            forget_opened_cubes()
    elapsed = time.perf_counter() - t_start
    result = _result(cube, options, maps, h, s, sing, rank, lobe_rel, resumed, len(tiles), elapsed)
    write_fit(out, result)
    if report:
        from .report import write_report

        write_report(out, result)
    return result


def _assemble(cube: BtfCube, tiles, done, options: FitOptions) -> dict:
    R, C, ch, K = cube.rows, cube.cols, cube.data.shape[-1], options.n_lobes
    shapes = {"rho_d": (ch,), "rho_s": (ch,), "lobe_c": (K, 3), "lobe_n": (K,)}
    maps = {}
    for key in _MAP_KEYS:
        sample = done[tiles[0]][key]
        maps[key] = np.zeros((R, C) + shapes.get(key, ()), dtype=sample.dtype)
    for t in tiles:
        r0, r1, c0, c1 = t
        for key in _MAP_KEYS:
            maps[key][r0:r1, c0:c1] = done[t][key]
    for key in ("rmse", "rel_rmse"):
        maps[key] = maps[key].astype(np.float64)
    return maps


def _tile_params(maps, tile) -> LafortuneParams:
    r0, r1, c0, c1 = tile
    t = (r1 - r0) * (c1 - c0)  # explicit: with no lobes (k = 0) a -1 could not be inferred
    ch = maps["rho_d"].shape[-1]
    k = maps["lobe_n"].shape[-1]
    return LafortuneParams(
        maps["rho_d"][r0:r1, c0:c1].reshape(t, ch),
        maps["rho_s"][r0:r1, c0:c1].reshape(t, ch),
        maps["lobe_c"][r0:r1, c0:c1].reshape(t, k, 3),
        maps["lobe_n"][r0:r1, c0:c1].reshape(t, k),
    )


def _result(cube, options, maps, h, s, sing, rank, lobe_rel, resumed, n_tiles, elapsed) -> FitResult:
    has = maps["status"] != FitStatus.NO_DATA
    rel = maps["rel_rmse"][has] if has.any() else np.zeros(1)
    chosen = {}
    for k, iso in zip(maps["n_lobes"][has].ravel(), maps["isotropic"][has].ravel()):
        key = f"{int(k)}" + ("" if k == 0 else ("i" if iso else "a"))
        chosen[key] = chosen.get(key, 0) + 1
    status = {FitStatus(v).name.lower(): int(np.count_nonzero(maps["status"] == v)) for v in np.unique(maps["status"])}
    summary = {
        "median_rel_rmse": float(np.median(rel)),
        "mean_rel_rmse": float(np.mean(rel)),
        "max_rel_rmse": float(np.max(rel)),
        "median_rel_rmse_lobes": float(np.median(lobe_rel[has])) if has.any() else 0.0,
        "texels": int(cube.rows * cube.cols),
        "texels_no_data": int(np.count_nonzero(~has)),
        "status": status,
        "chosen_models": dict(sorted(chosen.items())),
        "residual_rank": int(rank),
        "residual_singular_values": [float(v) for v in sing],
        "tiles": int(n_tiles),
        "tiles_resumed": int(resumed),
        "seconds": float(elapsed),
    }
    criterion = options.select or "fixed"
    attrs = {
        "cos_included": cube.cos_included,
        "pitch_m": float(cube.attrs.get("pitch_m", 0.0)),
        "working_space": cube.attrs.get("working_space", "sRGB"),
        "mode": options.mode,
        "solver": {"fast": "batched-lm" if not options.clusters else "clustered-nlopt",
                   "balanced": f"batched-lm+{options.algorithm}", "accurate": options.algorithm}[options.mode],
        "criterion": criterion if options.select != "tolerance" else f"tolerance {options.tolerance:g}",
        "options": options.to_dict(),
        "source": str(cube.path),
        "summary": summary,
    }
    params = LafortuneParams(maps["rho_d"], maps["rho_s"], maps["lobe_c"], maps["lobe_n"])
    extra = {k: maps[k] for k in ("n_lobes", "isotropic", "status", "criterion", "n_valid")}
    view_dirs = light_dirs = None
    if h is not None:
        h = h.reshape(rank, cube.n_views, cube.n_lights)
        # the residual's direction tables travel with it (a viewer needs no cube):
        # each direction seen from the sample as a whole, the normalised mean
        # of its per-texel directions
        view_dirs, light_dirs = mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
    return FitResult(params, maps["rmse"], maps["rel_rmse"], attrs, extra, h, s, view_dirs, light_dirs)

