"""The session report: what was captured, what failed, how long it took, and a contact sheet.

Written into the dataset folder at the end of every run (complete or not):

* ``report.json`` — status, counts, failures and retries, per-light and per-camera
  timings and link statistics, the calibration the session carries, and the
  (camera, light) pairs whose shortest exposure left more of the sample
  saturated than the plan allows (``saturated``);
* ``report.txt`` — the same for people, with the command that resumes an
  unfinished session;
* ``contact_sheet.png`` — one frame per camera (the longest exposure under
  the plan's middle light), demosaiced at half size by LibRaw in camera RGB,
  scaled to its 99.5th percentile and sRGB-encoded, labelled with camera,
  light and exposure.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..progress import log
from ..store.atomic import atomic_path, atomic_write_json, atomic_write_text

__all__ = ["report_dict", "format_report", "write_session_report", "contact_sheet"]


def report_dict(report) -> dict:
    ds = report.dataset
    stats = {}
    for cid, st in report.link_stats.items():
        d = asdict(st)
        d["MB_per_s"] = round(st.bytes_downloaded / st.download_s / 1e6, 2) if st.download_s > 0 else None
        stats[cid] = d
    return {
        "session_id": ds.session_id,
        "dataset": str(ds.path),
        "status": report.status,
        "stop_reason": report.stop_reason,
        "resumed": report.resumed,
        "repaired_on_resume": report.recovered,
        "pairs_total": report.pairs_total,
        "pairs_done": report.pairs_done,
        "frames_this_run": report.frames,
        "frames_in_dataset": len(ds.frames),
        "seconds": round(report.seconds, 3),
        "light_seconds": {k: round(v, 3) for k, v in report.light_seconds.items()},
        "brackets_per_light": report.brackets_per_light,
        "failures": [asdict(f) for f in report.failures],
        "retried": [asdict(f) for f in report.retried],
        "links": stats,
        "calibration": ds.manifest.get("calibration"),
        "max_saturated_fraction": report.max_saturated_fraction,
        # every finished pair left saturated, this run's and earlier runs' (from the dataset)
        "saturated": [{"camera": c, "light": l, **{k: v for k, v in e.items() if k not in ("camera", "light")}}
                      for (c, l), e in ds.saturated_pairs.items()],
    }


def format_report(d: dict) -> str:
    lines = [f"session {d['session_id']}: {d['status'].upper()}"
             + (f" ({d['stop_reason']})" if d["stop_reason"] else ""),
             f"  dataset        {d['dataset']}",
             f"  pairs          {d['pairs_done']} of {d['pairs_total']} (camera, light) pairs done",
             f"  frames         {d['frames_this_run']} taken by this run, {d['frames_in_dataset']} in the dataset",
             f"  time           {d['seconds']:.1f} s"]
    if d["resumed"]:
        lines.append(f"  resumed        yes; repaired: {'; '.join(d['repaired_on_resume']) or 'nothing'}")
    if d["light_seconds"]:
        ls = d["light_seconds"]
        lines.append(f"  per light      median {np.median(list(ls.values())):.2f} s, slowest {max(ls, key=ls.get)} "
                     f"{max(ls.values()):.2f} s")
    if d["links"]:
        lines.append("  cameras        captures, re-triggers, reconnects, corrupt downloads, download MB/s")
        for cid, st in d["links"].items():
            mbps = f"{st['MB_per_s']:.1f}" if st["MB_per_s"] is not None else "-"
            lines.append(f"    {cid:<12} {st['captures']:>5} {st['retriggers']:>4} {st['reconnects']:>4} {st['corrupt']:>4}  {mbps}")
    if d["retried"]:
        lines.append(f"  retried        {len(d['retried'])} pair(s) failed once and were tried again:")
        lines += [f"    camera {f['camera']} / light {f['light']}: {f['reason']}" for f in d["retried"]]
    cal = d.get("calibration")
    if cal:
        if cal.get("file"):
            lines.append(f"  calibration    {cal['file']}: {cal['origin']}, from {cal['source_path']}"
                         + (f" ({cal['source_created']})" if cal.get("source_created") else "")
                         + f", sha256 {cal['sha256'][:12]}…")
        else:
            lines.append(f"  calibration    {cal['origin']}")
    sat = d.get("saturated") or []
    if sat:
        lines.append(f"  SATURATED      {len(sat)} pair(s) keep more than {100 * d['max_saturated_fraction']:.2g} % "
                     "of the sample saturated at their shortest exposure (masked in the cube):")
        lines += [f"    camera {e['camera']} / light {e['light']}: {100 * e['fraction']:.2f} % at "
                  f"{1e3 * e['shortest_s']:.2f} ms ({e['stop']})" for e in sat]
    if d["failures"]:
        lines.append(f"  FAILED         {len(d['failures'])} pair(s) not captured:")
        lines += [f"    camera {f['camera']} / light {f['light']}: {f['reason']}" for f in d["failures"]]
    if d["status"] != "complete":
        lines.append(f"  to finish      btfkit capture resume {d['dataset']}")
    return "\n".join(lines)


def _srgb_preview(path: Path, max_side: int = 320) -> np.ndarray:
    import colour

    from .frame_check import raw_preview

    rgb = raw_preview(Path(path).read_bytes(), max_side, source=str(path))
    scale = np.percentile(rgb, 99.5) or 1.0
    return np.clip(colour.cctf_encoding(np.clip(rgb / scale, 0, 1), function="sRGB"), 0, 1)


def contact_sheet(ds, path, light: str | None = None) -> Path | None:
    """One frame per camera under ``light`` (default: the middle light that has frames)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lights = list(dict.fromkeys(f.light for f in ds.frames))
    if not lights:
        return None
    light = light if light in lights else lights[len(lights) // 2]
    order = [c.get("id") for c in ds.rig.get("cameras", [])]
    cams = sorted({f.camera for f in ds.frames if f.light == light}, key=lambda c: (order.index(c) if c in order else len(order), c))
    n = len(cams)
    cols = min(n, 6)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, cid in zip(axes.ravel(), cams):
        frame = ds.frames_for(cid, light)[0]  # bracket 0: the longest exposure
        try:
            ax.imshow(_srgb_preview(ds.frame_path(frame)))
        except Exception as exc:  # a damaged frame must not stop the report
            ax.text(0.5, 0.5, f"cannot decode:\n{type(exc).__name__}", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{cid}  {light}  {frame.exposure_s * 1e3:.1f} ms", fontsize=8)
    fig.suptitle(f"{ds.session_id}: one frame per camera", fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return Path(path)


def write_session_report(report) -> dict:
    """Write report.json, report.txt and contact_sheet.png into the dataset; return the dict."""
    d = report_dict(report)
    folder = report.dataset.path
    try:
        atomic_write_json(folder / "report.json", d)
        atomic_write_text(folder / "report.txt", format_report(d) + "\n")
        contact_sheet(report.dataset, folder / "contact_sheet.png")
    except OSError as exc:  # e.g. the disk is full: the dataset matters more than its report
        log(f"btfkit: session report not written: {exc}")
    return d
