"""``btfkit run``: a capture session to a fitted, rendered, reported result."""

from __future__ import annotations

import contextlib
import json

from .. import progress as _progress

__all__ = ["register"]


def register(sub) -> None:
    r = sub.add_parser("run", help="process, fit, render and report a session (resumable, stage by stage)",
                       description="btfkit run SESSION --out DIR [--config run.toml] [--scheduler ADDR] [--json]. "
                                   "Stages whose inputs did not change since they completed are skipped "
                                   "(docs/run.md).")
    r.add_argument("session", help="capture dataset folder")
    r.add_argument("--out", required=True, help="output folder: cube.zarr, fit/, renders/, report.html, stages.json")
    r.add_argument("--config", default=None, help="run TOML: [processing], [fit], [render] tables (docs/run.md)")
    r.add_argument("--calibration", default=None, help="calibration JSON instead of the session's own")
    r.add_argument("--scheduler", default=None, help="Dask scheduler address: processing and fitting run there")
    r.add_argument("--workers", type=int, default=None, help="local processes (default: the config's, else all cores)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--force", action="store_true",
                   help="redo finished stages made from other inputs (another session, calibration or options); "
                        "without it such a run is refused")
    r.set_defaults(run=_cmd_run)


def _cmd_run(a) -> int:
    from ..run import format_summary, run_pipeline

    with contextlib.ExitStack() as stack:
        state = {"stage": None, "up": None}

        def progress(stage, done, total):  # one bar (or log) per stage
            if stage != state["stage"]:
                stack.close()
                state["stage"], state["up"] = stage, stack.enter_context(_progress.progress(stage, total))
            state["up"](done, total)

        summary = run_pipeline(a.session, a.out, config=a.config, scheduler=a.scheduler, calibration=a.calibration,
                               workers=a.workers, progress=progress, force=a.force)
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0
