"""The ``btfkit`` command line.  Thin: parse, call the library, print."""

from __future__ import annotations

import argparse
import json
import sys

from ..errors import BtfkitError
from .. import progress as _progress
from .output import add_json, emit

__all__ = ["main", "build_parser"]


LOG_LEVELS = ("debug", "info", "warning", "error")


def _add_output_options(parser: argparse.ArgumentParser, top: bool) -> None:
    """--quiet, -v/--verbose and --log-level, accepted before or after the
    command (a subcommand's copy leaves the value of the one before it
    alone unless given)."""
    have = {o for a in parser._actions for o in a.option_strings}
    default = (lambda v: v) if top else (lambda v: argparse.SUPPRESS)
    if "--quiet" not in have:
        parser.add_argument("-q", "--quiet", action="store_true", default=default(False),
                            help="no progress or log lines (errors still go to stderr)")
    if "--verbose" not in have:
        parser.add_argument("-v", "--verbose", action="count", default=default(0),
                            help="more log lines: -v the devices' and libraries' INFO lines, -vv DEBUG")
    if "--log-level" not in have:
        parser.add_argument("--log-level", choices=LOG_LEVELS, default=default(None),
                            help="level of the log lines of btfkit and its libraries (default warning)")


def _add_everywhere(parser: argparse.ArgumentParser) -> None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _add_output_options(sub, top=False)
                _add_everywhere(sub)


def configure_logging(quiet: bool = False, verbose: int = 0, level: str | None = None) -> int:
    """The level of Python's log lines (btfkit's device modules, dask,
    distributed, …): ``level`` if given, else ERROR with ``quiet``, INFO with
    -v, DEBUG with -vv, WARNING otherwise.  Returns the level."""
    import logging

    if level is not None:
        lvl = getattr(logging, level.upper())
    elif quiet:
        lvl = logging.ERROR
    else:
        lvl = {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)
    logging.basicConfig(level=lvl, format="%(name)s: %(levelname)s: %(message)s", stream=sys.stderr, force=True)
    for name in ("distributed", "dask", "tornado", "asyncio", "fsspec", "numcodecs", "zarr", "matplotlib", "PIL"):
        logging.getLogger(name).setLevel(lvl)  # libraries that set their own levels follow ours
    return lvl


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    p = argparse.ArgumentParser(prog="btfkit", description="Run a BTF measurement lab end to end.")
    p.add_argument("--version", action="version", version=f"btfkit {__version__}")
    _add_output_options(p, top=True)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="simulate a dome session, process, fit and render it")
    d.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    d.add_argument("--seed", type=int, default=None, help="simulator seed (default: the rig's)")
    d.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    d.add_argument("--json", action="store_true", help="print the summary as JSON")
    d.add_argument("--workers", type=int, default=None, help="worker processes (default: the CPUs)")
    d.add_argument("--force", action="store_true",
                   help="replace an earlier demo in --out made with another rig or seed")

    c = sub.add_parser("capture", help="run a session plan now, or resume an unfinished session",
                       description="btfkit capture start PLAN --out SESSION [--rig RIG]  |  "
                                   "btfkit capture resume SESSION")
    cs = c.add_subparsers(dest="capture_command", required=True, metavar="ACTION")
    st = cs.add_parser("start", help="run a session plan (TOML) now",
                       description="btfkit capture start PLAN --out SESSION [--rig RIG]")
    st.add_argument("plan", help="session plan TOML")
    st.add_argument("--out", default=None, help="new dataset folder (default: the plan's output)")
    st.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    rs = cs.add_parser("resume", help="continue an unfinished session: nothing lost, nothing duplicated",
                       description="btfkit capture resume SESSION (the rig and plan are the ones the session recorded)")
    rs.add_argument("session", help="the unfinished dataset folder")
    for cp in (st, rs):
        cp.add_argument("--sim-faults", type=float, default=None, metavar="RATE",
                        help="rehearsal: inject random faults into the simulated devices, RATE per operation "
                             "(e.g. 0.05)")
        cp.add_argument("--sim-fault-seed", type=int, default=0, help="seed of the injected faults")
        cp.add_argument("--sim-fault-log", default=None, help="append each injected fault to this file")
        add_json(cp, "the session's summary")

    pr = sub.add_parser("process", help="build a BTF cube from a capture dataset")
    pr.add_argument("session", help="dataset folder")
    pr.add_argument("--out", required=True, help="cube folder (zarr)")
    pr.add_argument("--calibration", default=None,
                    help="calibration JSON (default: SESSION/calibration.json, the rig's, copied at capture start)")
    pr.add_argument("--config", default=None,
                    help="processing TOML (its keys and defaults: docs/configuration.md, Processing; no option of "
                         "this command sets one of them)")
    pr.add_argument("--workers", type=int, default=None, help="worker processes (default: the CPUs)")
    pr.add_argument("--force", action="store_true",
                    help="replace a cube at --out that was built from other inputs or options")
    add_json(pr, "the cube's shape and mask statistics")

    ds = sub.add_parser("dataset", help="capture dataset tools")
    dss = ds.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    v = dss.add_parser("verify", help="check every file against the manifest")
    v.add_argument("session", help="dataset folder")
    add_json(v, "the problems and warnings found")

    cf = sub.add_parser("config", help="configuration tools")
    cfs = cf.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    ck = cfs.add_parser("check", help="validate a config file")
    ck.add_argument("file", help="TOML file")
    add_json(ck, "the verdict")
    ck.add_argument("--kind", choices=["rig", "plan", "processing", "fitting", "run"], default=None,
                    help="what the file is (default: inferred from its keys)")
    ck.add_argument("--rig", default=None, help="with a plan: the rig its camera and light ids must name "
                                                "(default: the embedded simulated dome)")

    # Command groups that live in their own modules: each ``register(sub)``
    # adds its parsers and sets ``run`` (a function of the parsed args -> exit code).
    import importlib

    for name in _GROUP_MODULES:
        importlib.import_module(f"{__package__}.{name}").register(sub)
    _add_everywhere(p)
    return p


_GROUP_MODULES = ("fitting", "viewer", "rig", "schedule", "calibrate", "importing")
_GROUP_MODULES += ("reconstruct",)  # btfkit reconstruct: cli/reconstruct.py
_GROUP_MODULES += ("run", "info")  # btfkit run: cli/run.py; btfkit info: cli/info.py


def _cmd_demo(a) -> int:
    from ..pipeline import format_summary, run_demo

    summary = run_demo(a.out, rig_path=a.rig, seed=a.seed, workers=a.workers, force=a.force)
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0


def _cmd_capture(a) -> int:
    from ..config import SessionPlan, load_toml
    from ..errors import ConfigError
    from ..pipeline import capture_session, load_rig

    faults = None
    if a.sim_faults is not None:
        if not 0 <= a.sim_faults <= 0.5:
            raise ConfigError(f"--sim-faults {a.sim_faults:g}: a rate per operation in 0 … 0.5")
        faults = dict(rate=a.sim_faults, seed=a.sim_fault_seed, log_path=a.sim_fault_log)
    if a.capture_command == "resume":
        report = capture_session(None, None, a.session, resume=True, sim_faults=faults)
    else:
        plan = load_toml(a.plan, SessionPlan)
        out = a.out or plan.output
        if not out:
            raise ConfigError(f"{a.plan}: no output folder: give --out or set 'output' in the plan")
        report = capture_session(load_rig(a.rig), plan, out, sim_faults=faults)
    ds = report.dataset
    saturated = len(ds.saturated_pairs)
    emit(a, {"session": ds.path, "status": report.status, "complete": report.complete,
             "pairs_done": report.pairs_done, "pairs_total": report.pairs_total, "frames": len(ds.frames),
             "saturated_pairs": ds.saturated_pairs, "report": ds.path / "report.txt"},
         f"{ds.path}: {report.status}: {report.pairs_done} of {report.pairs_total} (camera, light) pairs, "
         f"{len(ds.frames)} frames" + (f", {saturated} pair(s) left saturated" if saturated else "")
         + f"; report in {ds.path / 'report.txt'}")
    # 0 complete; 3 incomplete (some pairs failed and were skipped) or stopped by the fault policy
    return 0 if report.complete else 3


def _cmd_process(a) -> int:
    from pathlib import Path

    from ..config import ProcessingConfig, load_toml
    from ..processing.build import build_cube, noise_model_from_rig
    from ..store.calibration import read_calibration, session_calibration_path
    from ..store.cube import mask_statistics
    from ..store.dataset import open_dataset

    cfg = load_toml(a.config, ProcessingConfig) if a.config else ProcessingConfig()  # a bad file: before any reading
    ds = open_dataset(a.session)
    cal = read_calibration(session_calibration_path(a.session, a.calibration))
    gain, read_noise = noise_model_from_rig(ds.rig, cal)
    _refuse_other_cube(a, ds, cal, cfg, gain, read_noise)
    with _progress.progress("process", None) as up:
        cube = build_cube(ds, cal, a.out, config=cfg, gain_e_per_dn=gain, read_noise_dn=read_noise, workers=a.workers,
                          progress=up, on_warning=lambda msg: _progress.log(f"btfkit: warning: {msg}"))
    stats = mask_statistics(cube)
    lines = [f"cube {a.out}: {cube.n_views} views × {cube.n_lights} lights × {cube.rows}×{cube.cols} texels",
             f"  valid samples  {100 * stats['valid_fraction']:.3f} % of {stats['samples']}"]
    for reason, r in stats["reasons"].items():
        if r["count"]:
            lines.append(f"  {reason:<14} {100 * r['fraction']:.3f} % ({r['count']} samples)")
    emit(a, {"cube": a.out, "shape": list(cube.shape), "mask": stats}, "\n".join(lines))
    for reason, limit in MASK_WARN_FRACTION.items():
        frac = stats["reasons"].get(reason, {}).get("fraction", 0.0)
        if frac > limit:
            print(f"btfkit: warning: {100 * frac:.2f} % of the cube's samples are {reason} (more than {100 * limit:g} %)"
                  + ("; the session's report.txt lists the pairs" if reason == "saturated" else ""), file=sys.stderr)
    return 0


def _refuse_other_cube(a, ds, cal, cfg, gain, read_noise) -> None:
    """A cube at --out built from other inputs is not replaced without --force
    (one built from the same ones is rebuilt: the same cube)."""
    from pathlib import Path

    from ..errors import BtfkitError, ConfigError
    from ..processing.build import cube_inputs
    from ..store.cube import open_cube

    out = Path(a.out)
    if not out.exists() or a.force:
        return
    try:
        old = open_cube(out).attrs.get("inputs") or {}
    except BtfkitError:
        raise ConfigError(f"{out}: exists and is not a readable cube: give another --out "
                          "(process replaces only cubes)") from None
    new = cube_inputs(ds, cal, cfg, gain_e_per_dn=gain, read_noise_dn=read_noise)
    if old.get("digest") != new["digest"]:
        what = [k for k in ("manifest_sha256", "calibration_sha256", "options", "cameras", "lights", "noise")
                if old.get(k) != new[k]]
        why = ("the " + ", ".join(w.replace("_sha256", "") for w in what) + (" differ" if len(what) > 1 else " differs")) if old else "it records no inputs"
        raise ConfigError(f"{out}: a cube built from other inputs is there ({why}): --force replaces it")


MASK_WARN_FRACTION = {"saturated": 0.001}  # process warns when more of a cube's samples are masked for this reason


def _cmd_dataset(a) -> int:
    from ..store.dataset import open_dataset

    ds = open_dataset(a.session)
    problems = ds.verify()
    warnings = ds.warnings()
    lines = problems + [f"warning: {w}" for w in warnings]
    if not problems:
        lines.append(f"{a.session}: all {len(ds.frames)} frames present and intact")
    emit(a, {"session": a.session, "frames": len(ds.frames), "intact": not problems, "problems": problems,
             "warnings": warnings}, "\n".join(lines))
    if problems:
        print(f"{a.session}: {len(problems)} problem(s) in {len(ds.frames)} frames", file=sys.stderr)
        return 1
    return 0


def _cmd_config(a) -> int:
    from ..config import FittingConfig, ProcessingConfig, RigConfig, RunConfig, SessionPlan
    from ..config.loading import check_toml
    from ..errors import ConfigError

    models = {"rig": RigConfig, "plan": SessionPlan, "processing": ProcessingConfig, "fitting": FittingConfig,
              "run": RunConfig}
    kind, model, problems = check_toml(a.file, models, a.kind)
    if kind == "plan" and model is not None:
        from ..pipeline import load_rig

        rig = load_rig(a.rig)
        for what, ids, have in (("cameras", model.cameras, [c.id for c in rig.cameras]),
                                ("lights", model.lights, [l.id for l in rig.lights])):
            if ids != "all":
                problems += [f"{a.file}: {what}: {i!r} is not a {what[:-1]} of the rig "
                             f"{a.rig or '<embedded default rig>'}" for i in ids if i not in have]
    if len(problems) == 1 and not a.json:  # one problem: the one-line error says it all
        raise ConfigError(problems[0])
    emit(a, {"file": a.file, "kind": kind, "valid": not problems, "problems": problems},
         "\n".join(problems) if problems else f"{a.file}: valid {kind} config")
    if problems:
        raise ConfigError(f"{a.file}: {len(problems)} problems in this {kind} config"
                          + ("" if a.json else " (listed above)"))
    return 0


_COMMANDS = {
    "demo": _cmd_demo,
    "capture": _cmd_capture,
    "process": _cmd_process,
    "dataset": _cmd_dataset,
    "config": _cmd_config,
}


#: options that may come before the command; the ones that take a value
_TOP_OPTIONS = {"-q", "--quiet", "-v", "--verbose"}
_TOP_VALUED = {"--log-level"}


def command_index(argv: list[str]) -> int:
    """Where the command word is in ``argv`` (after the options that may come before it).

    >>> command_index(["-vv", "--log-level", "info", "fit", "c"])
    3
    """
    i = 0
    while i < len(argv) and (argv[i] in _TOP_OPTIONS or argv[i].startswith("-v") and set(argv[i][1:]) == {"v"}
                             or argv[i] in _TOP_VALUED or argv[i].split("=")[0] in _TOP_VALUED):
        i += 2 if argv[i] in _TOP_VALUED else 1
    return i


def old_capture_spelling(argv: list[str]) -> tuple[list[str], bool]:
    """``btfkit capture PLAN …`` (the spelling before ``capture start``) as
    ``btfkit capture start PLAN …``; whether it was rewritten.

    >>> old_capture_spelling(["-q", "capture", "plan.toml", "--out", "s"])
    (['-q', 'capture', 'start', 'plan.toml', '--out', 's'], True)
    >>> old_capture_spelling(["capture", "resume", "s"])
    (['capture', 'resume', 's'], False)
    """
    i = command_index(argv)
    if i + 1 < len(argv) and argv[i] == "capture" and argv[i + 1] not in ("start", "resume", "-h", "--help"):
        return argv[:i + 1] + ["start"] + argv[i + 1:], True
    return list(argv), False


def main(argv=None) -> int:
    from .importing import old_export_spelling

    argv, old_spelling = old_capture_spelling(list(sys.argv[1:] if argv is None else argv))
    argv, old_export = old_export_spelling(argv, command_index(argv))
    args = build_parser().parse_args(argv)
    _progress.set_quiet(args.quiet)
    configure_logging(args.quiet, args.verbose, args.log_level)
    if old_spelling:
        _progress.log("btfkit: note: 'btfkit capture PLAN' is deprecated; it is 'btfkit capture start PLAN' now")
    if old_export:
        _progress.log(old_export)
    try:
        run = getattr(args, "run", None) or _COMMANDS[args.command]
        return run(args)
    except BtfkitError as e:
        print(f"btfkit: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("btfkit: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
