"""The fault campaign of processing and fitting: ``btfkit process`` and
``btfkit fit`` in child processes through a bad day.

Each run injects one kind of fault into each stage, its moments and sizes
drawn from a seeded generator:

* **kill**: SIGKILL (or SIGTERM) at a random moment, then the same command
  again until it finishes;
* **full disk**: the child may write files no larger than a random size
  (``RLIMIT_FSIZE``: the kernel refuses the write that would pass it, as a
  full disk refuses one), then the same command without the limit;
* **corrupt chunk** (fit): a random chunk of the cube truncated, garbled or
  deleted before the fit, then restored;
* **concurrent writers**: two of the same command into one output at once.

Every command must end with exit 0, or with exit ≠ 0 and a one-line
``btfkit: error:`` (no traceback); after a kill no worker process of the
killed command survives it; no temporary file or folder is left once the
stage has finished; and the final cube and fit are bit-identical to an
uninterrupted run's.  ``BTFKIT_PIPELINE_CAMPAIGN_RUNS`` (default 4, one
run per kind) and ``BTFKIT_PIPELINE_CAMPAIGN_SEED`` make it longer or
different.
"""

import contextlib
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import psutil
import pytest

from btfkit.config import ExposureConfig, SessionPlan
from btfkit.config.loading import dump_toml
from btfkit.rig.sim.campaign import campaign_rig

pytestmark = pytest.mark.slow

RUNS = int(os.environ.get("BTFKIT_PIPELINE_CAMPAIGN_RUNS", "4"))
SEED = int(os.environ.get("BTFKIT_PIPELINE_CAMPAIGN_SEED", "0"))
KINDS = ("kill", "full-disk", "corrupt-chunk", "concurrent")
MARK = "BTFKIT_CAMPAIGN_MARK"


def _cmd(stage, src, out):
    if stage == "process":
        return ["process", str(src), "--out", str(out), "--workers", "2"]
    return ["fit", str(src), "--out", str(out), "--mode", "fast", "--workers", "2"]


def _start(args, mark, fsize=None):
    def limit():  # in the child, before exec: writes past fsize fail with EFBIG instead of a signal
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    env = dict(os.environ, **{MARK: mark})
    return subprocess.Popen([sys.executable, "-m", "btfkit", "--quiet", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=env, preexec_fn=limit if fsize else None)


def _marked(mark):
    """Live processes started under ``mark`` (the command and its workers, which inherit it)."""
    found = []
    for p in psutil.process_iter(["pid"]):
        try:
            if p.status() != psutil.STATUS_ZOMBIE and p.environ().get(MARK) == mark:
                found.append(p.pid)
        except (psutil.Error, OSError):
            continue
    return found


class Tally:
    def __init__(self):
        self.c = Counter()
        self.problems = []

    def outcome(self, what, proc, err):
        """A finished command: exit 0, or a one-line btfkit error."""
        self.c["commands"] += 1
        if proc.returncode == 0:
            return True
        lines = err.strip().splitlines()
        if "Traceback" in err or len(lines) != 1 or not lines[0].startswith("btfkit: error: "):
            self.c["tracebacks"] += "Traceback" in err
            self.problems.append(f"{what}: exit {proc.returncode}: {err.strip()[-600:]}")
        else:
            self.c["clean errors"] += 1
        return False


def _run(tally, what, args, mark, fsize=None, timeout=300):
    proc = _start(args, mark, fsize)
    _, err = proc.communicate(timeout=timeout)
    return tally.outcome(what, proc, err), err


def _killed_run(tally, rng, what, args, mark, duration):
    """Start, kill at a random moment, check that nothing of it survives."""
    proc = _start(args, mark)
    time.sleep(rng.uniform(0.1, 1.0) * duration)
    sig = rng.choice([signal.SIGKILL, signal.SIGKILL, signal.SIGTERM])
    if proc.poll() is None:
        proc.send_signal(sig)
        tally.c["kills"] += 1
        tally.c["kills by SIGTERM"] += sig == signal.SIGTERM
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        tally.problems.append(f"{what}: still running 60 s after {signal.Signals(sig).name}")
    if proc.returncode not in (0, -signal.SIGKILL, -signal.SIGTERM, 128 + signal.SIGTERM, 130):
        tally.outcome(what, proc, err)
    deadline = time.monotonic() + 15
    while _marked(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = _marked(mark)
    if left:
        tally.c["orphans"] += len(left)
        tally.problems.append(f"{what}: {len(left)} process(es) outlived the killed command")
        for pid in left:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


def _temporaries(out: Path):
    beside = [p for p in out.parent.glob(f".{out.name}.*") if not p.name.endswith(".lock")]
    inside = list(out.rglob(".*.tmp")) if out.is_dir() else []
    return beside + inside


def _chunk_files(cube: Path):
    return sorted(p for p in (cube / "data").rglob("*") if p.is_file() and p.name != "zarr.json")


def _corrupt(rng, cube: Path):
    """Damage one chunk file of the cube's data; returns (path, original bytes)."""
    path = rng.choice(_chunk_files(cube))
    orig = path.read_bytes()
    how = rng.choice(["truncate", "garble", "delete"])
    if how == "truncate":
        path.write_bytes(orig[: rng.randrange(len(orig))])
    elif how == "garble":
        b = bytearray(orig)
        for _ in range(8):
            b[rng.randrange(len(b))] ^= 0xFF
        path.write_bytes(bytes(b))
    else:
        path.unlink()
    return path, orig


def _same_cube(a: Path, b: Path) -> bool:
    from btfkit.store.cube import open_cube

    x, y = open_cube(a), open_cube(b)
    same = all(np.array_equal(np.asarray(getattr(x, k)[...]), np.asarray(getattr(y, k)[...]))
               for k in ("data", "mask", "view_dirs", "light_dirs"))
    attrs = [{k: v for k, v in c.attrs.items() if k not in ("creation_id", "source")} for c in (x, y)]
    return same and attrs[0] == attrs[1]


def _same_fit(a: Path, b: Path) -> bool:
    from btfkit.store.fit import read_fit

    x, y = read_fit(a), read_fit(b)
    arrays = [(x.params.rho_d, y.params.rho_d), (x.params.rho_s, y.params.rho_s), (x.params.lobe_c, y.params.lobe_c),
              (x.params.lobe_n, y.params.lobe_n), (x.rmse, y.rmse), (x.rel_rmse, y.rel_rmse)]
    arrays += [(x.maps[k], y.maps[k]) for k in x.maps]
    return all(np.array_equal(p, q, equal_nan=p.dtype.kind == "f") for p, q in arrays) and set(x.maps) == set(y.maps)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A small session, and its cube and fit made without interruption."""
    work = tmp_path_factory.mktemp("campaign")
    rig = campaign_rig(2, 3)
    rig = rig.model_copy(update={"sample": rig.sample.model_copy(update={"rows": 16, "cols": 16})})
    (work / "rig.toml").write_text(dump_toml(rig))
    (work / "plan.toml").write_text(dump_toml(SessionPlan(sample_id="c", exposure=ExposureConfig(
        mode="fixed", brackets_s=[1 / 60]))))
    tally = Tally()
    ok, err = _run(tally, "capture", ["capture", "start", str(work / "plan.toml"), "--out", str(work / "S"),
                                      "--rig", str(work / "rig.toml")], "ref")
    assert ok, err
    times = {}
    for stage, src, out in (("process", work / "S", work / "ref.zarr"), ("fit", work / "ref.zarr", work / "ref-fit")):
        t = time.monotonic()
        ok, err = _run(tally, stage, _cmd(stage, src, out), "ref")
        assert ok, err
        times[stage] = time.monotonic() - t
    return work, times


def test_processing_and_fitting_through_kills_full_disks_corrupt_chunks_and_concurrent_writers(reference, capsys):
    work, times = reference
    tally = Tally()
    identical = Counter()
    # the largest file each stage writes (processing: its staging file, the cube uncompressed)
    from btfkit.store.cube import open_cube

    largest = {"process": 4 * int(np.prod(open_cube(work / "ref.zarr").shape)),  # float32 values
               "fit": max(p.stat().st_size for p in (work / "ref-fit").rglob("*") if p.is_file())}
    for r in range(RUNS):
        rng = random.Random(SEED * 7919 + r)
        kind = KINDS[r % len(KINDS)]
        tally.c[f"runs: {kind}"] += 1
        run = work / f"run{r}"
        run.mkdir()
        for stage, src, out in (("process", work / "S", run / "cube.zarr"), ("fit", run / "cube.zarr", run / "fit")):
            what, args, mark = f"run {r} {stage} ({kind})", _cmd(stage, src, out), f"run{r}-{stage}"
            if kind == "kill" or (kind == "corrupt-chunk" and stage == "process"):
                for _ in range(rng.randint(1, 2)):
                    _killed_run(tally, rng, what, args, mark + f"-k{tally.c['kills']}", times[stage])
            elif kind == "full-disk":
                # a limit below the largest file the stage writes: some write is refused
                fsize = rng.randint(512, largest[stage] - 1)
                tally.c["faults: full disk"] += 1
                before = sorted(p.name for p in run.iterdir())
                ok, err = _run(tally, what, args, mark, fsize=fsize)
                if ok:
                    tally.problems.append(f"{what}: finished although no file could pass {fsize} bytes")
                elif stage == "process" and sorted(p.name for p in run.iterdir()) != before:
                    tally.problems.append(f"{what}: a failed build left {sorted(p.name for p in run.iterdir())}")
            elif kind == "corrupt-chunk":
                path, orig = _corrupt(rng, src)
                tally.c["faults: corrupt chunk"] += 1
                ok, err = _run(tally, what, args, mark)
                if ok:
                    tally.problems.append(f"{what}: fitted a cube with a damaged chunk {path.name} without an error")
                elif str(src) not in err:
                    tally.problems.append(f"{what}: the error does not name the cube: {err.strip()}")
                path.write_bytes(orig)  # repaired: the rerun below must give the reference
            else:  # two writers at once
                tally.c["faults: concurrent writers"] += 1
                procs = [_start(args, mark + f"-{i}") for i in range(2)]
                for i, p in enumerate(procs):
                    _, err = p.communicate(timeout=300)
                    if not tally.outcome(f"{what} writer {i}", p, err):
                        tally.c["refused second writers"] += "is being written by" in err
            ok, err = _run(tally, f"{what}, final", args, mark + "-final")
            assert ok, f"{what}: the final uninterrupted command failed: {err}"
            left = _temporaries(out)
            if left:
                tally.problems.append(f"{what}: temporaries left: {[p.name for p in left]}")
            ref = work / ("ref.zarr" if stage == "process" else "ref-fit")
            same = (_same_cube if stage == "process" else _same_fit)(out, ref)
            identical[stage] += same
            if not same:
                tally.problems.append(f"{what}: the result differs from the uninterrupted one")
    c = tally.c
    summary = (f"processing/fitting fault campaign (seed {SEED}): {RUNS} runs "
               f"({', '.join(f'{k[6:]} {v}' for k, v in sorted(c.items()) if k.startswith('runs: '))}), "
               f"{c['commands']} commands checked, {c['kills']} kills ({c['kills by SIGTERM']} by SIGTERM), "
               f"{sum(v for k, v in c.items() if k.startswith('faults: '))} faults "
               f"({', '.join(f'{k[8:]} {v}' for k, v in sorted(c.items()) if k.startswith('faults: '))}), "
               f"{c['clean errors']} clean one-line errors ({c['refused second writers']} refused second writers), "
               f"{c['tracebacks']} tracebacks, {c['orphans']} orphaned workers; identical results: cubes "
               f"{identical['process']}/{RUNS}, fits {identical['fit']}/{RUNS}; problems {len(tally.problems)}")
    with capsys.disabled():
        print("\n" + summary)
    assert not tally.problems, "\n".join(tally.problems)
    assert identical["process"] == identical["fit"] == RUNS


def _in_small_tmpfs(folder: Path, size: str, argv: list[str]):
    """Run ``argv`` with a tmpfs of ``size`` mounted on ``folder`` (a private
    mount in an unprivileged user namespace: the disk fills for real)."""
    script = 'mount -t tmpfs -o size="$1" tmpfs "$2" && shift 2 && exec "$@"'
    return subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script, "sh", size,
                           str(folder), *argv], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("stage", ["process", "fit"])
def test_a_really_full_disk_is_the_one_line_error(reference, tmp_path, stage):
    work, _ = reference
    disk = tmp_path / "disk"
    disk.mkdir()
    probe = _in_small_tmpfs(disk, "64k", ["true"])
    if shutil.which("unshare") is None or probe.returncode != 0:
        pytest.skip(f"no unprivileged tmpfs here ({probe.stderr.strip()[:80]})")
    src = work / ("S" if stage == "process" else "ref.zarr")
    proc = _in_small_tmpfs(disk, "12k", [sys.executable, "-m", "btfkit", "--quiet",
                                         *_cmd(stage, src, disk / ("cube.zarr" if stage == "process" else "fit"))])
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"btfkit: error: {disk}/") and "No space left on device" in lines[0], lines
