"""A fault-injection campaign: sessions on the simulated dome through a bad day.

Each run captures a plan with ``btfkit capture`` in a child process while
random device faults are injected (:class:`~.faults.FaultInjector`: busy
bursts, drops and re-enumeration, silent misses, corrupt and truncated
objects, light-controller glitches), kills the process with SIGKILL at a
random point (after a random number of journal events) ``kills`` times,
resuming each time with ``btfkit capture resume``, and finally lets it
finish.  The dataset must then hold every (camera, light) pair of the plan:

* **lost**: pairs the plan asks for that the dataset does not have;
* **duplicated**: frames listed twice, or files on disk the manifest does
  not list;
* **corrupt**: listed frames whose file fails its sha256, or whose raw
  pixels fail the DNG's NewRawImageDigest.

All three must be zero for every run.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from ...config import ExposureConfig, SessionPlan, default_rig
from ...config.loading import dump_toml

__all__ = ["CampaignRun", "campaign_rig", "campaign_plan", "run_campaign", "format_campaign"]


@dataclass
class CampaignRun:
    run: int
    kills: int = 0
    starts: int = 0
    frames: int = 0
    pairs: int = 0
    lost: int = 0
    duplicated: int = 0
    corrupt: int = 0
    faults: Counter = field(default_factory=Counter)
    status: str = ""

    @property
    def clean(self) -> bool:
        return self.lost == self.duplicated == self.corrupt == 0 and self.status == "complete"


def campaign_rig(cameras: int = 3, lights: int = 4, wire: str = "usb"):
    """The default dome cut down to ``cameras`` × ``lights``, rendering fast (no supersampling, no readout wait)."""
    rig = default_rig()
    sim = rig.sim.model_copy(update={
        "supersample": 1, "camera_wire": wire,
        "timing": rig.sim.timing.model_copy(update={"readout_s": 0.0}),
    })
    return rig.model_copy(update={"cameras": rig.cameras[:cameras], "lights": rig.lights[:lights], "sim": sim})


def campaign_plan() -> SessionPlan:
    """Auto exposure (brackets where the glossy band saturates), short timeouts so faults cost little time."""
    return SessionPlan(
        sample_id="campaign",
        exposure=ExposureConfig(mode="auto", brackets_s=[1 / 60], step_stops=4.0, max_brackets=3),
        faults={"capture_timeout_s": 1.0, "operation_timeout_s": 2.0, "reconnect_backoff_s": 0.05, "pair_retries": 3,
                "reconnect_retries": 4, "capture_retries": 3, "corrupt_retries": 3},
    )


def _journal_lines(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return f.read().count(b"\n")
    except FileNotFoundError:
        return 0


def _audit(out: Path, row: CampaignRun) -> None:
    from ...rig.frame_check import CorruptFrameError, check_raw_frame
    from ...store.dataset import open_dataset, sha256_file

    ds = open_dataset(out)
    row.status = ds.manifest.get("status", "")
    planned = set(ds.planned_pairs())
    row.pairs = len(planned & set(ds.pairs_done))
    row.lost = len(planned - set(ds.pairs_done))
    listed = [f.file for f in ds.frames]
    on_disk = {p.relative_to(out).as_posix() for p in (out / "raw").rglob("*") if p.is_file()}
    row.duplicated = len(listed) - len(set(listed)) + len(on_disk - set(listed)) + len(ds._duplicates)
    row.frames = len(listed)
    for f in ds.frames:
        p = ds.frame_path(f)
        if not p.is_file() or sha256_file(p) != f.sha256:
            row.corrupt += 1
            continue
        try:
            check_raw_frame(p.read_bytes(), source=f.file)
        except CorruptFrameError:
            row.corrupt += 1


def run_campaign(workdir, *, runs: int = 3, kills: int = 2, rate: float = 0.05, seed: int = 0,
                 cameras: int = 3, lights: int = 4, wire: str = "usb", timeout_s: float = 300.0,
                 progress=None) -> list[CampaignRun]:
    """Run the campaign (see module doc) in ``workdir``; one :class:`CampaignRun` per run."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    rig_path, plan_path = workdir / "rig.toml", workdir / "plan.toml"
    rig_path.write_text(dump_toml(campaign_rig(cameras, lights, wire)))
    plan_path.write_text(dump_toml(campaign_plan()))
    rows = []
    for r in range(runs):
        out, log = workdir / f"run{r}", workdir / f"run{r}.faults"
        row = CampaignRun(r)
        for attempt in range(kills + 6):
            fresh = not (out / "manifest.json").exists()
            args = (["capture", "start", str(plan_path), "--out", str(out), "--rig", str(rig_path)] if fresh
                    else ["capture", "resume", str(out)])
            args += ["--sim-faults", str(rate), "--sim-fault-seed", str(seed * 10007 + r * 101 + attempt),
                     "--sim-fault-log", str(log)]
            proc = subprocess.Popen([sys.executable, "-m", "btfkit", "--quiet", *args],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            row.starts += 1
            deadline = time.monotonic() + timeout_s
            if row.kills < kills:
                target = _journal_lines(out / "journal.jsonl") + rng.randint(2, 30)
                while proc.poll() is None and _journal_lines(out / "journal.jsonl") < target:
                    if time.monotonic() > deadline:
                        break
                    time.sleep(0.005)
                if proc.poll() is None:
                    os.kill(proc.pid, signal.SIGKILL)
                    row.kills += 1
            try:
                _, err = proc.communicate(timeout=max(deadline - time.monotonic(), 1.0))
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate()
                raise RuntimeError(f"campaign run {r}: btfkit capture did not finish within {timeout_s:g} s")
            if proc.returncode not in (0, 3, -signal.SIGKILL):
                raise RuntimeError(f"campaign run {r}: btfkit capture exited {proc.returncode}: "
                                   f"{err.decode(errors='replace').strip().splitlines()[-1:]}")
            if proc.returncode == 0 and row.kills >= kills:
                break
        if log.exists():
            row.faults = Counter(line.split()[0] for line in log.read_text().splitlines() if line.strip())
        _audit(out, row)
        rows.append(row)
        if progress:
            progress(r + 1, runs)
    return rows


def format_campaign(rows: list[CampaignRun]) -> str:
    kinds = sorted({k for row in rows for k in row.faults})
    head = f"{'run':>3} {'starts':>6} {'kills':>5} {'pairs':>5} {'frames':>6} {'lost':>4} {'dup':>4} {'corrupt':>7}  faults injected"
    lines = [head, "-" * len(head)]
    total = Counter()
    for row in rows:
        total += row.faults
        faults = ", ".join(f"{k} {row.faults[k]}" for k in kinds if row.faults[k])
        lines.append(f"{row.run:>3} {row.starts:>6} {row.kills:>5} {row.pairs:>5} {row.frames:>6} {row.lost:>4} "
                     f"{row.duplicated:>4} {row.corrupt:>7}  {faults}")
    lines.append(f"all: {len(rows)} runs, {sum(r.kills for r in rows)} kills, {sum(total.values())} faults injected "
                 f"({', '.join(f'{k} {total[k]}' for k in kinds)}); lost {sum(r.lost for r in rows)}, "
                 f"duplicated {sum(r.duplicated for r in rows)}, corrupt {sum(r.corrupt for r in rows)}")
    return "\n".join(lines)
