"""``btfkit run`` against the same stages run as separate commands.

One session of the simulated dome (every camera, ``--lights`` of its
lights, auto exposure) is captured once.  Then, on that session, as
subprocesses, each timed by its wall clock:

* the stages as separate commands: ``btfkit process``, ``btfkit fit``,
  ``btfkit render`` (the preview) and ``btfkit render --sequence
  turntable`` (the frames), with the options ``btfkit run`` uses;
* ``btfkit run`` into a new folder (all of the above, plus the mask
  statistics, the measured-vs-fitted pairs and the HTML report);
* ``btfkit run`` again on the finished folder (every stage up to date).

The table gives wall and CPU times (of the command and the processes it
waits for; with ``--workers`` above 1 the pool's workers are not counted,
hence one worker by default) and two ratios: run ÷ the separate commands' sum (target ≤ 1.1×)
and rerun ÷ run (target < 0.1×).  On a machine shared with other work the
wall time follows the others' load; the CPU time much less.  Each
measurement is repeated ``--repeats`` times, the order alternating, and
the median is shown, with each repeat's wall-time ratio.

    python benchmarks/bench_run.py              # 10 lights, 48² texels (about 4 minutes on 2 cores)
    python benchmarks/bench_run.py --smoke      # 2 lights, no supersampling (seconds)
"""

from __future__ import annotations

import argparse
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.store.calibration import write_calibration

BTFKIT = [sys.executable, "-m", "btfkit", "--quiet"]


def capture(folder: Path, n_lights: int, supersample: int) -> Path:
    rig = default_rig()
    rig = rig.model_copy(update={"sim": rig.sim.model_copy(update={"supersample": supersample})})
    dome = SimDome(rig, seed=0)
    step = max(1, len(rig.lights) // n_lights)
    plan = SessionPlan(sample_id="bench-run", lights=[l.id for l in rig.lights][::step][:n_lights],
                       exposure=ExposureConfig(mode="auto", brackets_s=[1.0 / 60.0], step_stops=4.0))
    session = folder / "session"
    run_session(rig, plan, session, {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome))
    write_calibration(session / "calibration.json", dome.true_calibration())
    return session


def timed(argv) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the command and every process it started)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(argv, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{p.stderr[-3000:]}")
    return dt, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def separate(session: Path, out: Path, a) -> dict:
    """The stages as the commands a technician would type."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    proc = out / "processing.toml"
    proc.write_text(f"tile = {a.tile}\n")
    w = ["--workers", str(a.workers)]
    size = f"{a.size}x{a.size}"
    return {
        "process": timed(BTFKIT + ["process", str(session), "--out", str(out / "cube.zarr"), "--config", str(proc)] + w),
        "fit": timed(BTFKIT + ["fit", str(out / "cube.zarr"), "--out", str(out / "fit"), "--mode", a.mode] + w),
        "render": timed(BTFKIT + ["render", str(out / "fit"), "-o", str(out / "preview.png"), "--size", size,
                                  "--view", "35,270", "--light", "30,90"]),
        "turntable": timed(BTFKIT + ["render", str(out / "fit"), "-o", str(out / "turntable"), "--sequence",
                                     "turntable", "--frames", str(a.frames), "--mesh", "sphere", "--size", size,
                                     "--view", "45,270", "--light", "40,120"]),
    }


def run_config(folder: Path, a) -> Path:
    cfg = folder / "run.toml"
    cfg.write_text(f"workers = {a.workers}\n[processing]\ntile = {a.tile}\n[fit]\nmode = \"{a.mode}\"\n"
                   f"[render]\nsize = {a.size}\nturntable_frames = {a.frames}\npairs = {a.pairs}\n")
    return cfg


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="2 lights, no supersampling, tiny renders (seconds)")
    p.add_argument("--lights", type=int, default=10)
    p.add_argument("--workers", type=int, default=1,
                   help="local processes of process and fit (default 1: pool workers' CPU time is not counted)")
    p.add_argument("--mode", default="balanced", choices=["fast", "balanced", "accurate"])
    p.add_argument("--tile", type=int, default=16)
    p.add_argument("--size", type=int, default=384, help="render size (pixels, square)")
    p.add_argument("--frames", type=int, default=12, help="turntable frames")
    p.add_argument("--pairs", type=int, default=4, help="measured-vs-fitted pairs of the report")
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args(argv)
    supersample = 3
    if a.smoke:
        a.lights, a.mode, a.size, a.frames, a.pairs, a.repeats, a.workers = 2, "fast", 64, 2, 1, 1, 1
        supersample = 1
    with tempfile.TemporaryDirectory(prefix="bench_run_") as tmp:
        tmp = Path(tmp)
        print(f"... capturing {a.lights} lights × every camera", file=sys.stderr, flush=True)
        session = capture(tmp, a.lights, supersample)
        cfg = run_config(tmp, a)
        rows = {"separate": [], "run": [], "rerun": []}
        for i in range(a.repeats):
            print(f"... repeat {i + 1}/{a.repeats}", file=sys.stderr, flush=True)
            order = ("separate", "run") if i % 2 == 0 else ("run", "separate")
            for what in order:
                if what == "separate":
                    rows["separate"].append(separate(session, tmp / "separate", a))
                else:
                    out = tmp / "run"
                    if out.exists():
                        shutil.rmtree(out)
                    argv = BTFKIT + ["run", str(session), "--out", str(out), "--config", str(cfg)]
                    rows["run"].append(timed(argv))
                    rows["rerun"].append(timed(argv))
    med = statistics.median

    def both(values):  # [(wall, cpu)] → (median wall, median cpu)
        return med(v[0] for v in values), med(v[1] for v in values)

    stages = {k: both([r[k] for r in rows["separate"]]) for k in rows["separate"][0]}
    sums = [(sum(v[0] for v in r.values()), sum(v[1] for v in r.values())) for r in rows["separate"]]
    total, run, rerun = both(sums), both(rows["run"]), both(rows["rerun"])
    ratios = [r[0] / s_[0] for r, s_ in zip(rows["run"], sums)]
    print(f"btfkit run vs separate commands: 5 cameras × {a.lights} lights, 48×48 texels, fit mode {a.mode}, "
          f"{a.workers} workers, renders {a.size}², {a.frames} turntable frames; median of {a.repeats}")
    print(f"{'what':<46} {'wall s':>7} {'ratio':>6} {'CPU s':>7} {'ratio':>6}")
    print("-" * 76)
    for k, (w, c) in stages.items():
        print(f"  btfkit {k:<38} {w:>7.2f} {'':>6} {c:>7.2f}")
    print(f"{'separate commands, sum':<46} {total[0]:>7.2f} {1.0:>6.2f} {total[1]:>7.2f} {1.0:>6.2f}")
    print(f"{'btfkit run (+ mask statistics, pairs, report)':<46} {run[0]:>7.2f} {run[0] / total[0]:>6.2f} "
          f"{run[1]:>7.2f} {run[1] / total[1]:>6.2f}   target ≤ 1.1")
    print(f"{'btfkit run again (every stage up to date)':<46} {rerun[0]:>7.2f} {rerun[0] / run[0]:>6.3f} "
          f"{rerun[1]:>7.2f} {rerun[1] / run[1]:>6.3f}   of the run, target < 0.1")
    print(f"wall-time ratio of each repeat (run ÷ separate): {', '.join(f'{r:.2f}' for r in ratios)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
