"""``btfkit run`` on a small session of the simulated dome: the report,
resuming by content, SIGKILL at any moment, and Dask against local."""

import base64
import json
import random
import shutil
import signal
import subprocess
import sys
import time
from html.parser import HTMLParser

import numpy as np
import pytest

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.errors import ConfigError
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.run import output_identity, run_pipeline
from btfkit.store.calibration import write_calibration
from btfkit.store.cube import open_cube
from btfkit.store.fit import read_fit

pytestmark = pytest.mark.slow

#: small and quick: 9 tiles of 16² texels (so a fit can be stopped between
#: tiles), tiny renders, one local process (in-process: no pool to start)
CONFIG = """\
workers = 1
[processing]
tile = 16
[fit]
mode = "fast"
[render]
size = 64
turntable_frames = 2
pairs = 2
"""


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Three cameras of the default dome under three lights, one fixed
    exposure (the glossy highlight saturates: masked samples), rendered
    without supersampling (quick), with the rig's calibration in the dataset."""
    tmp = tmp_path_factory.mktemp("run")
    rig = default_rig()
    rig = rig.model_copy(update={"sim": rig.sim.model_copy(update={"supersample": 1})})
    dome = SimDome(rig, seed=2)
    plan = SessionPlan(sample_id="run-test", cameras=["cam0", "cam1", "cam3"], lights=["L00", "L07", "L14"],
                       exposure=ExposureConfig(mode="fixed", brackets_s=[1.0 / 60.0]))
    run_session(rig, plan, tmp / "session", {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome))
    write_calibration(tmp / "session" / "calibration.json", dome.true_calibration())
    (tmp / "run.toml").write_text(CONFIG)
    return tmp / "session", tmp / "run.toml"


@pytest.fixture(scope="module")
def run_a(session, tmp_path_factory):
    """An uninterrupted run: the reference."""
    sess, cfg = session
    out = tmp_path_factory.mktemp("a") / "out"
    seen = []
    summary = run_pipeline(sess, out, config=cfg, progress=lambda stage, d, t: seen.append(stage))
    return out, summary, seen


def _fit_arrays(fit_dir):
    f = read_fit(fit_dir)
    p = f.params
    return {"rho_d": p.rho_d, "rho_s": p.rho_s, "lobe_c": p.lobe_c, "lobe_n": p.lobe_n, "rmse": f.rmse,
            "rel_rmse": f.rel_rmse, **{k: v for k, v in f.maps.items()}}


def _assert_same_fit(a, b):
    fa, fb = _fit_arrays(a), _fit_arrays(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        a, b = np.asarray(fa[k]), np.asarray(fb[k])
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), k  # bit for bit


def _assert_same_cube(a, b):
    ca, cb = open_cube(a), open_cube(b)
    assert ca.shape == cb.shape
    assert np.asarray(ca.data[...]).tobytes() == np.asarray(cb.data[...]).tobytes()
    assert np.array_equal(np.asarray(ca.mask[...]), np.asarray(cb.mask[...]))


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.src, self.href, self.tags = [], [], set()

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        for k, v in attrs:
            if k == "src":
                self.src.append(v)
            elif k == "href":
                self.href.append(v)


def test_every_stage_ran_and_progress_names_it(run_a):
    out, s, seen = run_a
    assert all(st["ran"] for st in s["stages"].values())
    for stage in ("process", "fit", "render", "report"):
        assert any(name.startswith(stage) for name in seen), stage
    records = json.loads((out / "stages.json").read_text())["stages"]
    assert [records[n]["status"] for n in ("process", "fit", "render", "report")] == ["done"] * 4
    V, L, R, C, _ = s["cube"]["shape"]
    assert (V, L, R, C) == (3, 3, 48, 48)
    m = s["mask_statistics"]
    assert m["samples"] == V * L * R * C and 0 < m["valid_fraction"] < 1
    assert m["reasons"]["saturated"]["count"] > 0
    assert s["fit"]["model"] == "lafortune"


def test_report_is_one_file_with_every_image_embedded(run_a):
    out, s, _ = run_a
    page = (out / "report.html").read_text()
    links = _Links()
    links.feed(page)
    # preview, turntable frames, pairs, fit maps and the contact sheet at least
    assert len(links.src) >= 1 + 2 + 2 + 2
    import cv2

    for src in links.src:
        assert src.startswith("data:image/png;base64,"), src[:80]
        img = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0
    assert all(h.startswith("#") for h in links.href), links.href
    assert "<link" not in page and "url(" not in page
    for section in ("Session", "Calibration", "mask statistics", "Fit", "Measured and fitted", "Renders"):
        assert section in page, section
    for reason in s["mask_statistics"]["reasons"]:
        assert reason in page


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed")
def test_report_opens_in_headless_chromium(run_a, tmp_path):
    out, _, _ = run_a
    p = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path}",
                        "--dump-dom", (out / "report.html").as_uri()], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "<h1>btfkit run: session</h1>" in p.stdout
    assert p.stdout.count("data:image/png;base64,") >= 7


def test_rerun_after_completion_does_nothing(run_a, session):
    out, _, _ = run_a
    sess, cfg = session
    before = (out / "stages.json").read_text()
    ids = {p: output_identity(out / p) for p in ("cube.zarr", "fit", "renders", "report.html")}
    s = run_pipeline(sess, out, config=cfg)
    assert not any(st["ran"] for st in s["stages"].values())
    assert (out / "stages.json").read_text() == before
    assert {p: output_identity(out / p) for p in ids} == ids


def _kill_at(argv, out, delay=None, until=None):
    """Start ``btfkit run``; SIGKILL it after ``delay`` seconds or as soon
    as ``until()`` holds; True when it was killed (not finished before)."""
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    try:
        while proc.poll() is None:
            if (delay is not None and time.monotonic() - t0 >= delay) or (until is not None and until()):
                proc.send_signal(signal.SIGKILL)
                proc.wait(30)
                return True
            if time.monotonic() - t0 > 300:
                raise AssertionError("btfkit run did not finish in 300 s")
            time.sleep(0.01)
        assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]
        return False
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _argv(sess, out, cfg):
    return [sys.executable, "-m", "btfkit", "--quiet", "run", str(sess), "--out", str(out), "--config", str(cfg)]


@pytest.fixture(scope="module")
def killed_at_random(session, run_a, tmp_path_factory):
    """A run SIGKILLed at a seeded random moment of its first run's span, then run again."""
    sess, cfg = session
    out = tmp_path_factory.mktemp("killed") / "out"
    # the command's span: its start-up (timed on the finished reference, where it does nothing else) + the work
    t0 = time.monotonic()
    subprocess.run(_argv(sess, run_a[0], cfg), check=True, capture_output=True, timeout=300)
    span = time.monotonic() - t0 + run_a[1]["seconds"]
    delay = random.Random(14).uniform(0.1, 0.9) * span
    killed = _kill_at(_argv(sess, out, cfg), out, delay=delay)
    after_kill = json.loads((out / "stages.json").read_text())["stages"] if (out / "stages.json").exists() else {}
    s = run_pipeline(sess, out, config=cfg)
    return out, s, killed, after_kill


def test_run_killed_at_a_random_moment_gives_the_same_fit(run_a, killed_at_random):
    out, s, killed, after_kill = killed_at_random
    assert killed, "the run finished before the kill: the delay is meant to fall inside it"
    done_before = {n for n, r in after_kill.items() if r["status"] == "done"}
    assert all(not s["stages"][n]["ran"] for n in done_before)  # what was done stays done
    assert any(st["ran"] for st in s["stages"].values())  # the rest was finished
    _assert_same_cube(run_a[0] / "cube.zarr", out / "cube.zarr")
    _assert_same_fit(run_a[0] / "fit", out / "fit")


def test_run_killed_during_the_fit_resumes_its_tiles(run_a, session, tmp_path_factory):
    sess, cfg = session
    out = tmp_path_factory.mktemp("midfit") / "out"
    tiles = out / "fit" / "tiles"
    assert _kill_at(_argv(sess, out, cfg), out, until=lambda: len(list(tiles.glob("tile_*.npz"))) >= 1)
    rec = json.loads((out / "stages.json").read_text())["stages"]
    assert rec["process"]["status"] == "done" and rec["fit"]["status"] == "started"
    s = run_pipeline(sess, out, config=cfg)
    assert not s["stages"]["process"]["ran"] and s["stages"]["fit"]["ran"]
    assert s["fit"]["summary"]["tiles_resumed"] >= 1
    _assert_same_fit(run_a[0] / "fit", out / "fit")


def test_changed_fit_option_redoes_the_fit_not_the_processing(killed_at_random, session, tmp_path):
    out, _, _, _ = killed_at_random
    sess, cfg = session
    cube_id = output_identity(out / "cube.zarr")
    seeded = tmp_path / "seeded.toml"
    seeded.write_text(cfg.read_text().replace('mode = "fast"', 'mode = "fast"\nseed = 1'))
    with pytest.raises(ConfigError, match=r"its fit stage was made from other inputs \(fit differs\): --force redoes it"):
        run_pipeline(sess, out, config=seeded)
    assert output_identity(out / "cube.zarr") == cube_id
    s = run_pipeline(sess, out, config=seeded, force=True)
    ran = {n: st["ran"] for n, st in s["stages"].items()}
    assert ran == {"process": False, "fit": True, "render": True, "report": True}
    assert output_identity(out / "cube.zarr") == cube_id
    assert read_fit(out / "fit").attrs["options"]["seed"] == 1
    # and a render option redoes only the renders and the report
    small = tmp_path / "small.toml"
    small.write_text(seeded.read_text().replace("turntable_frames = 2", "turntable_frames = 1"))
    s = run_pipeline(sess, out, config=small, force=True)
    assert {n: st["ran"] for n, st in s["stages"].items()} == {"process": False, "fit": False, "render": True,
                                                               "report": True}


def test_dask_cluster_equals_local(run_a, session, tmp_path):
    from distributed import Client, LocalCluster

    sess, cfg = session
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        s = run_pipeline(sess, tmp_path / "out", config=cfg, scheduler=client)
    assert all(st["ran"] for st in s["stages"].values())
    _assert_same_cube(run_a[0] / "cube.zarr", tmp_path / "out" / "cube.zarr")
    _assert_same_fit(run_a[0] / "fit", tmp_path / "out" / "fit")


def test_bad_config_is_one_line_and_writes_nothing(session, tmp_path):
    sess, _ = session
    bad = tmp_path / "bad.toml"
    bad.write_text("[fit]\nlobez = 2\n")
    out = tmp_path / "out"
    p = subprocess.run(_argv(sess, out, bad), capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert p.stderr.startswith("btfkit: error:") and "lobez" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()
    ok = subprocess.run([sys.executable, "-m", "btfkit", "config", "check", str(session[1]), "--kind", "run"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
