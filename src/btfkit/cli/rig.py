"""``btfkit rig sim|list|selftest``: the dome's devices."""

from __future__ import annotations

import sys
from pathlib import Path

from .. import progress as _progress
from .output import add_json, emit
from .overwrite import refusal

__all__ = ["register"]


def register(sub) -> None:
    r = sub.add_parser("rig", help="the dome's cameras and lights: simulate, list, self-test")
    rs = r.add_subparsers(dest="rig_command", required=True, metavar="ACTION")

    s = rs.add_parser("sim", help="serve the simulated dome's devices (PTP/IP cameras, light controller on a pty) until Ctrl-C")
    s.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    s.add_argument("--seed", type=int, default=None, help="simulator seed (default: the rig's)")
    s.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    s.set_defaults(run=_cmd_sim)

    ls = rs.add_parser("list", help="find cameras and light controllers; print model, serial number and state")
    ls.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    ls.add_argument("--wire", choices=["usb", "ptpip"], default=None, help="wire of simulated cameras (default: the rig's)")
    ls.add_argument("--usb", action="store_true", help="also scan the host's USB buses for PTP cameras")
    add_json(ls, "one object per device")
    ls.set_defaults(run=_cmd_list)

    st = rs.add_parser("selftest", help="toggle each light and take a dark and a lit frame per camera")
    st.add_argument("--rig", default=None, help="rig TOML (default: the embedded simulated dome)")
    st.add_argument("--wire", choices=["usb", "ptpip"], default=None, help="wire of simulated cameras (default: the rig's)")
    st.add_argument("--exposure", type=float, default=1 / 60, help="exposure time in seconds (default 1/60)")
    st.add_argument("--out", default=None, help="keep the test frames in this folder")
    st.add_argument("--force", action="store_true",
                    help="replace the frames of an earlier test in --out (refused without it: frames are never the "
                         "same twice)")
    add_json(st, "every check and the verdict")
    st.set_defaults(run=_cmd_selftest)

    cp = rs.add_parser("campaign", help="fault-injection campaign on the simulated dome: faults, kill -9, resume, audit")
    cp.add_argument("--runs", type=int, default=3, help="sessions to run (default 3)")
    cp.add_argument("--kills", type=int, default=2, help="SIGKILLs per run, each followed by a resume")
    cp.add_argument("--rate", type=float, default=0.05, help="fault probability per PTP operation")
    cp.add_argument("--seed", type=int, default=0, help="seed of the faults and kills (default 0)")
    cp.add_argument("--wire", choices=["usb", "ptpip"], default="usb", help="wire of the simulated cameras (default usb)")
    cp.add_argument("--out", default=None, help="keep the runs' datasets here (default: a temporary folder)")
    cp.add_argument("--force", action="store_true",
                    help="remove an earlier campaign's runs in --out first (refused without it: they would be "
                         "resumed and mixed with this one)")
    cp.set_defaults(run=_cmd_campaign)


def _cmd_campaign(a) -> int:
    import tempfile

    from ..rig.sim.campaign import format_campaign, run_campaign

    if a.out:
        _clear_campaign(Path(a.out), a.force)
    with tempfile.TemporaryDirectory(prefix="btfkit-campaign-") as tmp:
        with _progress.progress("campaign runs", a.runs) as up:
            rows = run_campaign(a.out or tmp, runs=a.runs, kills=a.kills, rate=a.rate, seed=a.seed, wire=a.wire,
                                progress=up)
    print(format_campaign(rows))
    return 0 if all(r.clean for r in rows) else 1


def _cmd_sim(a) -> int:
    import threading

    from ..pipeline import load_rig
    from ..rig.sim.devices import SimDevices

    rig = load_rig(a.rig)
    with SimDevices(rig, wire="ptpip", seed=a.seed) as sim:
        print(f"simulated dome {rig.name!r}: {len(rig.cameras)} cameras on PTP/IP, light controller on a pty")
        for cam in rig.cameras:
            server = sim.servers[cam.id]
            print(f"  camera {cam.id:<8} serial {cam.serial:<10} {server.url}   gphoto2 --port {server.gphoto2_port}")
        print(f"  lights  {'':<8} serial {sim.light_serial:<10} {sim.light_port}")
        print("Ctrl-C stops." if a.duration is None else f"stopping after {a.duration:g} s.", flush=True)
        try:
            threading.Event().wait(a.duration)
        except KeyboardInterrupt:
            pass
    return 0


def _cmd_list(a) -> int:
    from ..pipeline import load_rig
    from ..rig.inventory import format_rows, list_rig, scan_usb

    from ..rig.sim.devices import start_simulator

    rows = list_rig(load_rig(a.rig), wire=a.wire, simulator=start_simulator)
    if a.usb:
        rows += scan_usb()
    emit(a, {"devices": rows, "ok": all(r.ok for r in rows)}, format_rows(rows))
    bad = [r for r in rows if not r.ok]
    if bad:
        print(f"btfkit: {len(bad)} device(s) did not answer", file=sys.stderr)
        return 1
    return 0


def _clear_campaign(out: Path, force: bool) -> None:
    """An earlier campaign's files in ``out`` are refused, or removed with ``force``."""
    import shutil

    earlier = sorted([*out.glob("run[0-9]*"), *(out / n for n in ("rig.toml", "plan.toml") if (out / n).exists())])
    if earlier and not force:
        raise refusal(out, "holds an earlier campaign's runs")
    for p in earlier:
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def _cmd_selftest(a) -> int:
    from ..pipeline import load_rig
    from ..rig.inventory import selftest
    from ..rig.sim.devices import start_simulator

    if a.out and Path(a.out).is_dir() and any(Path(a.out).iterdir()) and not a.force:
        raise refusal(a.out, "holds the frames of an earlier test")
    rig = load_rig(a.rig)
    with _progress.progress("selftest", len(rig.lights) + len(rig.cameras)) as up:
        result = selftest(rig, wire=a.wire, exposure_s=a.exposure, out=a.out, progress=up,
                          simulator=start_simulator)
    status = {"PASS": "pass", "FAIL": "fail", "SKIP": "skipped"}  # skipped: the check could not run
    checks = [{"device": d, "status": status[result.status(i)], "passed": ok, "detail": t}
              for i, (d, ok, t) in enumerate(result.lines)]
    emit(a, {"passed": result.passed, "skipped": len(result.skipped), "checks": checks}, result.format())
    return 0 if result.passed else 1
