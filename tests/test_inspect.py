from __future__ import annotations

import numpy as np
import pytest
from mcap.writer import Writer

import gsc_replay.logs.writer as W
from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.logs import topics as T
from gsc_replay.logs.inspect import inspect_log, phase_segments
from gsc_replay.logs.writer import write_episode
from tests.fixtures.episodes import make_episode


def test_summary_of_a_complete_file(synthetic_log):
    path, ep = synthetic_log
    s = inspect_log(path)
    assert s["complete"] and s["error"] is None
    js = s["topics"][T.TOPIC_JOINT_STATES]
    assert js["count"] == ep.n_slots == 75
    assert js["rate_hz"] == pytest.approx(1000.0)
    assert js["median_step_ms"] == pytest.approx(1.0) and js["gaps"] == 0
    assert s["topics"][T.TOPIC_TF]["count"] == len(ep.tf_slots) == 8
    assert s["duration_s"] == pytest.approx(0.074)
    assert s["joint_names"] == list(ep.joint_names)
    assert sum(p["messages"] for p in s["phases"]) == ep.n_slots
    assert [p["phase"] for p in s["phases"]] == [ep.phase_names[i] for i in dict.fromkeys(ep.phase.tolist())]
    assert s["episode"]["task"] == "pick_place"


def test_gaps_are_counted(tmp_path):
    ep = make_episode(n_slots=50)
    ep.t_ns[30:] += 7_000_000  # a 8 ms hole after slot 29
    s = inspect_log(write_episode(tmp_path / "gap.mcap", ep))
    js = s["topics"][T.TOPIC_JOINT_STATES]
    assert js["gaps"] == 1 and js["largest_gap_ms"] == pytest.approx(8.0)


def test_truncated_file_reports_what_is_readable(tmp_path, monkeypatch):
    monkeypatch.setattr(W, "BLOCK_SLOTS", 100)
    ep = make_episode(n_slots=600)
    path = write_episode(tmp_path / "full.mcap", ep)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    s = inspect_log(cut)
    assert not s["complete"] and "truncated" in s["error"]
    js = s["topics"][T.TOPIC_JOINT_STATES]
    assert 0 < js["count"] < 600
    assert js["first_ns"] == ep.t_ns[0] and js["last_ns"] == ep.t_ns[js["count"] - 1]
    assert s["episode"]["task"] == "pick_place"


def test_errors(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"PK\x03\x04 zip")
    with pytest.raises(LogFormatError, match="not an MCAP"):
        inspect_log(tmp_path / "x.mcap")

    with open(tmp_path / "nojoints.mcap", "wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        w.add_message(cid, 1, b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00", 1)
        w.finish()
    with pytest.raises(TopicError, match=r"no joint-state topic.*/chatter"):
        inspect_log(tmp_path / "nojoints.mcap")


def test_phase_segments():
    t = np.arange(6) * 1_000_000
    seg = phase_segments(t, ["a", "a", "b", "b", "b", "a"])
    assert [(s["phase"], s["messages"]) for s in seg] == [("a", 2), ("b", 3), ("a", 1)]
    assert seg[1]["start_s"] == pytest.approx(0.002) and seg[1]["duration_s"] == pytest.approx(0.003)
    assert seg[-1]["end_s"] == pytest.approx(0.006)
