"""``btfkit run``: one session to a fitted, rendered, reported result.

Four stages, each writing into the output folder ``DIR``::

    process   SESSION + its calibration  →  DIR/cube.zarr      (+ mask statistics)
    fit       DIR/cube.zarr              →  DIR/fit/           (the fitting's representation choice)
    render    DIR/fit/ + DIR/cube.zarr   →  DIR/renders/       (preview, turntable, measured vs fitted)
    report    all of the above           →  DIR/report.html    (one file, every image embedded)

Stages resume by content.  ``DIR/stages.json`` (rewritten atomically)
records per stage the sha256 of its inputs — the session manifest's and
the calibration's sha256, the stage's options, and the identity of the
upstream stages' outputs (their files' names, sizes and modification
times) — and, once it finished, the identity of its own output.  A stage
whose recorded inputs and output are unchanged is skipped, so a rerun
after completion reads a few small files and stops; a changed option
redoes its stage, whose new output changes the inputs of every stage after
it.  A stage interrupted (``kill -9`` included) is redone on the next run,
and the fit continues from the tiles it had saved (``btfkit.fitting.driver``);
the cube, the renders and the report are written to temporary names and
renamed whole, so a half-written one never shows.  One run at a time may
use ``DIR`` (an advisory lock, released by the kernel when its holder dies).

This module is the pipeline that ties processing, fitting and the viewer
together (DESIGN.md: only ``cli`` and a pipeline module do).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .config import RunConfig, load_toml
from .errors import ConfigError, DataError
from .progress import log
from .store.atomic import atomic_directory, atomic_write_json

__all__ = ["STAGES", "RUN_FORMAT", "run_pipeline", "load_run_config", "session_calibration", "format_summary",
           "StageRecords", "output_identity"]

STAGES = ("process", "fit", "render", "report")
RUN_FORMAT = "btfkit-run"
RUN_VERSION = 1
#: bumped when a stage's code changes what it writes for the same inputs
_STAGE_VERSIONS = {"process": 1, "fit": 1, "render": 2, "report": 2}
#: processing options that change how much memory it uses, not what it writes
_NOT_IN_KEY = ("memory_bytes",)


# --- inputs ------------------------------------------------------------------------------


def load_run_config(config) -> RunConfig:
    """A :class:`RunConfig` from None (the defaults), a RunConfig, a dict, or a TOML path."""
    if config is None:
        return RunConfig()
    if isinstance(config, RunConfig):
        return config
    if isinstance(config, dict):
        from pydantic import ValidationError

        try:
            return RunConfig.model_validate(config)
        except ValidationError as e:
            err = e.errors()[0]
            raise ConfigError(f"run config: {'.'.join(map(str, err['loc']))}: {err['msg']}") from None
    return load_toml(config, RunConfig)


def session_calibration(session, override=None) -> Path:
    """The calibration file ``btfkit run`` processes ``session`` with: the
    one given (``--calibration``), else the copy the session took at capture
    start (:func:`btfkit.store.calibration.session_calibration_path`)."""
    from .store.calibration import session_calibration_path

    return Path(session_calibration_path(session, override=override))


def _sha256(path) -> str:
    from .store.dataset import sha256_file

    return sha256_file(path)


def _jsonable(obj):
    """``obj`` with numpy scalars as Python numbers and NaN/inf as None (JSON has neither)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def output_identity(*paths) -> str:
    """The identity of a stage's output: sha256 of every file's relative
    name, size and modification time (cheap: no file is read)."""
    entries = []
    for p in paths:
        p = Path(p)
        if p.is_file():
            st = p.stat()
            entries.append((p.name, st.st_size, st.st_mtime_ns))
        elif p.is_dir():
            for root, dirs, files in os.walk(p):
                dirs.sort()
                for name in sorted(files):
                    f = Path(root) / name
                    st = f.stat()
                    entries.append((str(f.relative_to(p.parent)), st.st_size, st.st_mtime_ns))
        else:
            entries.append((p.name, None, None))
    return _digest(entries)


# --- stage records -------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class StageRecords:
    """``DIR/stages.json``: per stage its inputs, their key and, once done, its output's identity."""

    def __init__(self, out: Path, session: Path):
        self.path = out / "stages.json"
        self.data = {"format": RUN_FORMAT, "version": RUN_VERSION, "session": str(session), "stages": {}}
        self.previous_session = None  # the session the folder's stages were made from, if any
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text())
            except (OSError, ValueError) as e:
                raise DataError(f"{self.path}: not readable as JSON ({e}); remove it to start the run afresh") from None
            if not isinstance(data, dict) or data.get("format") != RUN_FORMAT:
                raise DataError(f"{self.path}: format is {data.get('format') if isinstance(data, dict) else None!r}, "
                                f"expected {RUN_FORMAT!r}")
            self.data = data
            self.previous_session = data.get("session")
            self.data["session"] = str(session)

    def get(self, name: str) -> dict | None:
        return self.data["stages"].get(name)

    def _save(self) -> None:
        atomic_write_json(self.path, self.data)

    def start(self, name: str, key: str, inputs: dict) -> None:
        self.data["stages"][name] = {"status": "started", "key": key, "inputs": inputs, "started": _now()}
        self._save()

    def done(self, name: str, output: str, seconds: float, result: dict) -> None:
        rec = self.data["stages"][name]
        rec.update(status="done", output=output, seconds=round(seconds, 3), finished=_now(), result=_jsonable(result))
        self._save()


@contextlib.contextmanager
def _run_lock(out: Path):
    """Hold ``DIR/.run.lock`` (flock) while the run writes ``DIR``."""
    lock = out / ".run.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataError(f"{out}: another btfkit run is writing this folder (lock {lock})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def _remove_temporaries(out: Path) -> None:
    """Temporary copies that an interrupted run left in ``DIR`` (we hold its lock)."""
    for p in out.iterdir():
        if p.name.startswith(".") and (p.name.endswith(".tmp") or ".old-" in p.name):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()


# --- the stages ------------------------------------------------------------------------


def _process(session: Path, calibration: Path, cube_path: Path, cfg: RunConfig, workers, scheduler, say) -> dict:
    from .processing.build import build_cube, noise_model_from_rig
    from .store.calibration import read_calibration
    from .store.cube import mask_statistics
    from .store.dataset import open_dataset

    ds = open_dataset(session)
    cal = read_calibration(calibration)
    gain, read_noise = noise_model_from_rig(ds.rig, cal)
    warnings = []

    def warn(msg):
        warnings.append(msg)
        log(f"btfkit: warning: {msg}")

    cube = build_cube(ds, cal, cube_path, config=cfg.processing, gain_e_per_dn=gain, read_noise_dn=read_noise,
                      workers=workers, scheduler=scheduler, on_warning=warn,
                      progress=lambda d, t: say("process (camera, light)", d, t))
    stats = mask_statistics(cube, progress=lambda d, t: say("process: mask statistics (tiles)", d, t))
    return {"shape": list(cube.shape), "tile": cube.tile, "mask_statistics": stats, "warnings": warnings[:50],
            "n_warnings": len(warnings)}


def _fit(cube_path: Path, fit_path: Path, cfg: RunConfig, workers, scheduler, say) -> dict:
    from .fitting.driver import fit_cube
    from .fitting.options import FitOptions
    from .store.cube import open_cube

    f = cfg.fit
    cube = open_cube(cube_path)
    rep = f.chosen_representation
    if rep == "lafortune" and not f.holdout:
        opts = FitOptions.from_config(f, cos_included=cube.cos_included)
        res = fit_cube(cube, fit_path, opts, workers=workers, scheduler=scheduler,
                       progress=lambda d, t: say("fit (tiles)", d, t))
    else:
        from .fitting.represent import fit_representation

        res = fit_representation(cube, fit_path, representation=rep, lobes=f.lobes, colour=f.colour, ranks=f.rank,
                                 clusters=f.basis_clusters, tolerance=f.tolerance, budget=f.budget,
                                 holdout=f.holdout, seed=f.seed, mode=f.mode, workers=workers, scheduler=scheduler,
                                 progress=lambda stage, d, t: say(f"fit: {stage}", d, t))
    summary = dict(res.attrs.get("summary", {}))
    tried = summary.pop("candidates", None)  # every size of every family: the fit's report.md lists them
    if tried is not None:
        summary["candidates_tried"] = len(tried)
    return {"model": res.model, "representation": rep, "summary": summary}


def _stage_fit(resume: bool, fit_path: Path) -> None:
    """The fit's saved tiles belong to the inputs recorded with them: an
    interrupted fit of the same inputs continues from them, any other is
    removed (its tiles were fitted to another cube)."""
    if not resume and fit_path.exists():
        shutil.rmtree(fit_path)


# --- the pipeline ------------------------------------------------------------------------


def _check_inputs(session: Path, out: Path, calibration) -> Path:
    """Refuse a run that cannot start (before anything is written); the calibration file it uses."""
    if not (session / "manifest.json").is_file():
        raise DataError(f"{session}: not a capture dataset (no manifest.json)")
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder")
    if out.exists() and any(p.name not in (".run.lock",) for p in out.iterdir()) and not (out / "stages.json").exists():
        raise DataError(f"{out}: exists and is not a btfkit run folder (no stages.json); refusing to write into it")
    cal_path = session_calibration(session, calibration)
    from .store.calibration import read_calibration

    read_calibration(cal_path)  # a bad calibration stops the run before anything is written
    return cal_path


class _Stages:
    """Runs a stage unless its recorded inputs and output are unchanged; keeps what ran and how long."""

    #: input keys that name an upstream stage's output: a stage that follows a rerun upstream is not refused
    #: per stage, the inputs that are earlier stages' outputs (redone upstream, not other inputs)
    UPSTREAM = {"process": (), "fit": ("cube",), "render": ("cube", "fit"), "report": ("cube", "fit", "renders")}

    def __init__(self, records: StageRecords, force: bool = False):
        self.records = records
        self.force = force
        self.ran: dict[str, bool] = {}
        self.seconds: dict[str, float] = {}

    def output(self, name: str) -> str:
        return self.records.get(name)["output"]

    def run(self, name: str, inputs: dict, outputs: list, work) -> dict:
        """The stage's result: recorded if it is up to date, else ``work(resume)``'s (then recorded)."""
        records = self.records
        inputs = {"version": _STAGE_VERSIONS[name], **inputs}
        key = _digest(inputs)
        rec = records.get(name)
        if rec and rec.get("status") == "done" and rec.get("key") == key \
                and rec.get("output") == output_identity(*outputs):
            log(f"run: {name}: up to date, skipped")
            self.ran[name], self.seconds[name] = False, 0.0
            return rec["result"]
        if rec and rec.get("status") == "done" and rec.get("key") != key and not self.force:
            self._refuse(name, rec.get("inputs") or {}, inputs)
        resume = bool(rec) and rec.get("status") == "started" and rec.get("key") == key
        why = ("continuing an interrupted run" if resume else "first run" if rec is None
               else "inputs changed" if rec.get("key") != key else "its output changed or is missing"
               if rec.get("status") == "done" else "redoing an interrupted run with new inputs")
        log(f"run: {name}: {why}")
        records.start(name, key, inputs)
        t0 = time.perf_counter()
        result = work(resume)
        dt = time.perf_counter() - t0
        records.done(name, output_identity(*outputs), dt, result)
        self.ran[name], self.seconds[name] = True, dt
        return records.get(name)["result"]

    def _refuse(self, name: str, old: dict, new: dict) -> None:
        """A finished stage made from other inputs (not only a rerun upstream) is not redone without
        --force.  New frames in the same session (a resumed capture) are not other inputs."""
        before = self.records.previous_session
        other_session = before is not None and before != self.records.data["session"]
        differ = ["session"] if other_session else []
        differ += [k for k in sorted(set(old) | set(new))
                   if k not in (*self.UPSTREAM[name], "version", "manifest_sha256") and old.get(k) != new.get(k)]
        if differ:
            where = self.records.path.parent
            raise ConfigError(f"{where}: its {name} stage was made from other inputs ({', '.join(differ)} "
                              f"{'differ' if len(differ) > 1 else 'differs'}): --force redoes it")


def _run_stages(session: Path, out: Path, cal_path: Path, cfg: RunConfig, paths: dict, workers, client, say,
                force: bool = False):
    """The four stages in order (the caller holds the run lock): their records and results."""
    _remove_temporaries(out)
    records = StageRecords(out, session)
    stages = _Stages(records, force)
    base = {"manifest_sha256": _sha256(session / "manifest.json"), "calibration": str(cal_path.resolve()),
            "calibration_sha256": _sha256(cal_path)}
    proc_opts = {k: v for k, v in cfg.processing.model_dump(mode="json").items() if k not in _NOT_IN_KEY}
    render_opts = cfg.render.model_dump(mode="json")

    processed = stages.run("process", {**base, "processing": proc_opts}, [paths["cube"]],
                           lambda resume: _process(session, cal_path, paths["cube"], cfg, workers, client, say))
    cube_id = stages.output("process")

    def fit_work(resume):
        _stage_fit(resume, paths["fit"])
        return _fit(paths["cube"], paths["fit"], cfg, workers, client, say)

    fitted = stages.run("fit", {"cube": cube_id, "fit": cfg.fit.model_dump(mode="json")}, [paths["fit"]], fit_work)
    fit_id = stages.output("fit")

    def render_work(resume):
        from .run_report import render_stage

        with atomic_directory(paths["renders"]) as tmp:
            os.chmod(tmp, 0o777 & ~_umask())  # a folder as mkdir makes it, not mkdtemp's 0700
            return render_stage(paths["cube"], paths["fit"], Path(tmp), cfg.render, say)

    rendered = stages.run("render", {"cube": cube_id, "fit": fit_id, "render": render_opts}, [paths["renders"]],
                          render_work)
    render_id = stages.output("render")
    check = _check_report(session)

    def report_work(resume):
        from .run_report import write_report

        write_report(paths["report"], session=session, calibration=cal_path, check=check,
                     cube=paths["cube"], fit=paths["fit"], renders=paths["renders"], processed=processed,
                     fitted=fitted, rendered=rendered, records=records.data, say=say)
        return {"bytes": paths["report"].stat().st_size}

    facts = check.parent / "check.json" if check else None
    report_inputs = {**base, "check": _sha256(check) if check else None,
                     "check_json": _sha256(facts) if facts and facts.is_file() else None, "cube": cube_id,
                     "fit": fit_id,
                     "renders": render_id}
    stages.run("report", report_inputs, [paths["report"]], report_work)
    return {"stages": stages, "base": base, "check": check, "processed": processed, "fitted": fitted,
            "rendered": rendered}


def run_pipeline(session_dir, out_dir, *, config=None, scheduler=None, calibration=None, workers=None,
                 progress=None, force=False) -> dict:
    """Process, fit, render and report one session into ``out_dir``.

    Stages whose inputs are unchanged since they last completed are skipped
    (module doc).

    Parameters
    ----------
    session_dir : path
        The capture dataset (a folder with ``manifest.json``).
    out_dir : path
        The run folder (made if missing; an existing one must hold ``stages.json``).
    config : RunConfig, dict or path, optional
        A :class:`~btfkit.config.RunConfig`, a dict of one, or the path of a
        run TOML (default: the defaults).
    scheduler : str or distributed.Client, optional
        A Dask scheduler address ("tcp://host:8786") or a client: processing
        and fitting run there (the same results as a local run).
    calibration : path, optional
        A calibration file instead of the session's own.
    workers : int, optional
        Local processes (default: the config's, else all cores).
    force : bool
        Redo a finished stage whose own inputs (session, calibration, the
        stage's options) differ from the ones it was made from; without it
        such a run is refused before anything is written (``ConfigError``).
    progress : callable, optional
        ``progress(stage, done, total)``.

    Returns
    -------
    dict
        The summary (also written to ``DIR/summary.json``).
    """
    t_start = time.perf_counter()
    session = Path(session_dir).absolute()
    out = Path(out_dir).absolute()  # the fit names its cube by path: the same wherever the run is started from
    cfg = load_run_config(config)
    workers = workers or cfg.workers
    say = progress or (lambda stage, done, total: None)
    cal_path = _check_inputs(session, out, calibration)
    out.mkdir(parents=True, exist_ok=True)

    from .workers import dask_client

    clients = contextlib.ExitStack()  # one client for both stages, closed at the end if opened here
    client = clients.enter_context(dask_client(scheduler)) if scheduler is not None else None

    paths = {"cube": out / "cube.zarr", "fit": out / "fit", "renders": out / "renders", "report": out / "report.html"}
    try:
        with _run_lock(out):
            r = _run_stages(session, out, cal_path, cfg, paths, workers, client, say, force)
    finally:
        clients.close()

    stages, check, processed = r["stages"], r["check"], r["processed"]
    summary = {
        "session": str(session),
        "out": str(out),
        "report": str(paths["report"]),
        "calibration": {"path": str(cal_path), "sha256": r["base"]["calibration_sha256"]},
        "check_report": str(check) if check else None,
        "stages": {n: {"ran": stages.ran[n], "seconds": round(stages.seconds[n], 3),
                       "recorded_seconds": stages.records.get(n).get("seconds")} for n in STAGES},
        "cube": {"path": str(paths["cube"]), "shape": processed["shape"]},
        "mask_statistics": processed["mask_statistics"],
        "fit": {"path": str(paths["fit"]), **r["fitted"]},
        "renders": {"path": str(paths["renders"]), **r["rendered"]},
        "seconds": round(time.perf_counter() - t_start, 3),
    }
    if any(stages.ran.values()) or not (out / "summary.json").exists():
        atomic_write_json(out / "summary.json", summary)
    return summary


def _check_report(session: Path) -> Path | None:
    """The pre-session calibration check's report in the dataset, if there is one."""
    for pattern in ("check/index.html", "checks/index.html", "calibration-check/index.html", "*check*.html",
                    "*/*check*.html", "*check*/index.html"):
        found = sorted(p for p in session.glob(pattern) if p.is_file())
        if found:
            return found[0]
    return None


def format_summary(s: dict) -> str:
    """The summary as a technician reads it."""
    m = s["mask_statistics"]
    V, L, R, C, _ = s["cube"]["shape"]
    fit = s["fit"]
    fs = fit.get("summary", {})
    err = fs.get("median_rel_rmse", fs.get("rel_rmse"))
    lines = [f"btfkit run {s['session']} → {s['out']}", ""]
    for name, st in s["stages"].items():
        what = f"ran {st['seconds']:.1f} s" if st["ran"] else f"up to date (took {st['recorded_seconds'] or 0:.1f} s)"
        lines.append(f"  {name:<8} {what}")
    reasons = ", ".join(f"{k} {100 * v['fraction']:.3f} %" for k, v in m["reasons"].items() if v["count"])
    lines += ["",
              f"cube     {V} views × {L} lights × {R}×{C} texels; valid {100 * m['valid_fraction']:.2f} %"
              + (f" (masked: {reasons})" if reasons else ""),
              f"fit      {fit['model']}" + (f", relative RMSE {err:.4f}" if err is not None else "")
              + (f", chosen {fs['chosen']}" if "chosen" in fs else "")
              + (f", models {', '.join(f'{k}: {v}' for k, v in fs['chosen_models'].items())}"
                 if fs.get("chosen_models") else ""),
              f"report   {s['report']}",
              f"time     {s['seconds']:.1f} s"]
    return "\n".join(lines)
