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
