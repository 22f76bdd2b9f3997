"""The dataset journal under concurrent writers, and dataset verification against the plan."""

import json
import threading

from btfkit.store.dataset import create_dataset, open_dataset


def test_concurrent_journal_lines_are_all_whole(tmp_path):
    ds = create_dataset(tmp_path / "s", session_id="j", sample_id="x", rig={})
    n_threads, n_lines = 16, 50

    def writer(k):
        for i in range(n_lines):
            ds.journal("tick", thread=k, i=i, pad="x" * (k * 37 % 300))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ds.close()
    lines = (tmp_path / "s" / "journal.jsonl").read_text().splitlines()
    events = [json.loads(l) for l in lines]  # every line parses: no interleaving
    ticks = [(e["thread"], e["i"]) for e in events if e["event"] == "tick"]
    assert sorted(ticks) == [(k, i) for k in range(n_threads) for i in range(n_lines)]
    for k in range(n_threads):  # each thread's lines in its own order
        assert [i for t, i in ticks if t == k] == list(range(n_lines))


def test_verify_names_pairs_the_plan_asks_for(tmp_path):
    rig = {"cameras": [{"id": "a"}, {"id": "b"}], "lights": [{"id": "L1"}, {"id": "L2"}]}
    ds = create_dataset(tmp_path / "s", session_id="v", sample_id="x", rig=rig, plan={"cameras": "all", "lights": ["L2"]})
    ds.add_frame(b"frame-a", camera="a", serial="A", light="L2", exposure_s=0.01, iso=100, bracket=0)
    ds.mark_pair_done("a", "L2", 1)
    ds.add_frame(b"frame-b", camera="b", serial="B", light="L2", exposure_s=0.01, iso=100, bracket=0)
    ds.commit()
    assert open_dataset(tmp_path / "s").verify() == [
        "camera b under light L2: not captured completely (1 frame(s) of an unfinished bracket set)"]


def test_manifest_rewrites_list_exactly_the_current_frames(tmp_path):
    """The entries kept between rewrites follow re-takes, dropped pairs and edits of an earlier snapshot."""
    from dataclasses import asdict

    ds = create_dataset(tmp_path / "s", session_id="m", sample_id="x", rig={})
    for light in ("L0", "L1"):
        for b in range(2):
            ds.add_frame(bytes([b]) * 10, camera="c0", serial="S0", light=light, exposure_s=0.01, iso=100, bracket=b)
    ds.commit()
    first = json.loads((tmp_path / "s" / "manifest.json").read_text())["frames"]
    assert first == [asdict(f) for f in ds.frames] and len(first) == 4
    ds.manifest["frames"][0]["size"] = -1  # an edit of the snapshot in memory does not reach the next rewrite
    ds.add_frame(b"retaken", camera="c0", serial="S0", light="L0", exposure_s=0.02, iso=100, bracket=1)
    ds.drop_pair("c0", "L1")
    ds.commit()
    frames = json.loads((tmp_path / "s" / "manifest.json").read_text())["frames"]
    assert frames == [asdict(f) for f in ds.frames]
    assert [(f["light"], f["bracket"], f["size"]) for f in frames] == [("L0", 0, 10), ("L0", 1, 7)]
    assert [asdict(f) for f in open_dataset(tmp_path / "s").frames] == frames
