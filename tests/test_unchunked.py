"""An MCAP written without chunking (valid, but without the chunk and message indexes the fast reader reads by):
the bundled push-and-pull episode rewritten so with the mcap library's ``Writer(use_chunking=False)``, read
record by record to the same trajectory, array for array, replayed to the same figures and inspected to the
same topics as the episode itself; a truncated or damaged one refused in one line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer

from gsc_replay.cli import main
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import topics as T
from gsc_replay.logs.inspect import inspect_log
from gsc_replay.logs.trajectory import load_trajectory

LOG = Path(__file__).resolve().parents[1] / "datasets/default/push_pull_seed0.mcap"
SLOTS = "300"
"""Slots the replays run (the loads read the whole episode)."""


def rewrite(src: Path, dst: Path, **writer_options) -> Path:
    """``src`` rewritten by the mcap library's Writer with ``writer_options``: its header's profile, every
    schema, channel (with its metadata), metadata record and message (in file order, with its times and
    sequence number)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        w = Writer(g, **writer_options)
        w.start(profile=r.get_header().profile, library="test_unchunked")
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), dict(c.metadata))
                    for cid, c in sorted(summary.channels.items())}
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for _, ch, msg in r.iter_messages(log_time_order=False):
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def flat(tmp_path_factory) -> Path:
    return rewrite(LOG, tmp_path_factory.mktemp("unchunked") / "flat.mcap", use_chunking=False)


def assert_same_trajectory(a, b) -> None:
    """Every array of two trajectories equal (exactly), and every other field but the source's path."""
    arrays = 0
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
            arrays += 1
        elif f.name == "source":
            assert {**x, "path": None} == {**y, "path": None}
        else:
            assert x == y, f.name
    assert arrays == 11  # t_ns, q, dq, tau, width, closed, force, object, phase, q_true, dq_true: none left out


def test_the_rewritten_file_is_unchunked_and_complete(flat):
    """What the test files are: no chunk at all, every message of the episode, a valid summary."""
    index, orig = R.read_index(flat), R.read_index(LOG)
    assert orig.chunked and orig.chunk_indexes
    assert not index.chunked and index.chunk_indexes == []
    assert index.message_count == sum(c.count for c in orig.channels.values()) == 56881
    assert {c.topic: c.count for c in index.channels.values()} == {c.topic: c.count for c in orig.channels.values()}
    assert index.metadata == orig.metadata and index.profile == orig.profile == "ros2"


def test_an_unchunked_mcap_loads_to_the_same_trajectory(flat):
    a, b = load_trajectory(LOG), load_trajectory(flat)
    assert_same_trajectory(a, b)
    assert b.n_slots == 7029 and b.task == "push_pull" and b.phase_names == a.phase_names
    assert b.source["messages"] == 6973 and b.source["truth_topic"] == T.TOPIC_TRUTH_JOINT_STATES
    assert b.source["warnings"] == [] and b.truth_problem is None


def test_each_topic_reads_to_the_same_raw_messages(flat):
    """Below the trajectory: every topic's log times and payloads, byte for byte, as the fast path reads them."""
    ia, ib = R.read_index(LOG), R.read_index(flat)
    for topic in ia.topics:
        ra, rb = R.read_topic(ia, topic), R.read_topic(ib, topic)
        np.testing.assert_array_equal(ra.log_time_ns, rb.log_time_ns, err_msg=topic)
        assert ra.all_payloads() == rb.all_payloads(), topic
        assert (ra.rows is None) == (rb.rows is None), topic  # fixed-size topics stay bulk-decodable
    ja, jb = R.read_joint_states(ia), R.read_joint_states(ib)
    for f in ("stamp_ns", "log_time_ns", "position", "velocity", "effort"):
        np.testing.assert_array_equal(getattr(ja, f), getattr(jb, f), err_msg=f)
    assert ja.names == jb.names


def test_replay_of_an_unchunked_mcap_gives_the_same_figures(flat, tmp_path):
    runner = CliRunner()
    out = {}
    for name, log in (("chunked", LOG), ("flat", flat)):
        js = tmp_path / f"{name}.json"
        r = runner.invoke(main, ["replay", str(log), "--seeds", "0", "--max-slots", SLOTS, "--variant", "wired,fs",
                                 "--out", str(js)])
        assert r.exit_code == 0, r.output
        out[name] = (r.stdout, json.loads(js.read_text()))
    (text_a, a), (text_b, b) = out["chunked"], out["flat"]
    assert text_b.splitlines()[0] == text_a.splitlines()[0].replace(str(LOG), str(flat))
    rows = {line.split()[0]: line for line in text_a.splitlines() if line.split()[:1] in (["Wired"], ["FS"])}
    assert set(rows) == {"Wired", "FS"}
    for method, line in rows.items():
        assert line in text_b.splitlines(), method  # the same printed figures, digit for digit
    assert a["variants"] == b["variants"]  # and every figure behind them, exactly
    wired, fs = b["variants"]["wired"], b["variants"]["fs"]
    assert wired["packets_sent"] == 300 and wired["cumulative_load_bytes"] == 300 * 44
    assert fs["cumulative_load_bytes"] < wired["cumulative_load_bytes"] and fs["load_reduction_pct"] > 0
    assert b["n_slots"] == a["n_slots"] == 300 and b["trajectory"]["format"] == "mcap"


def test_inspect_of_an_unchunked_mcap_reports_the_same_topics(flat):
    a, b = inspect_log(LOG), inspect_log(flat)
    assert b["complete"] and b["error"] is None
    assert b["topics"] == a["topics"]  # types, counts, rates, steps, gaps
    counts = {c.topic: c.count for c in R.read_index(LOG).channels.values()}
    assert {t: v["count"] for t, v in b["topics"].items()} == counts
    assert b["topics"][T.TOPIC_JOINT_STATES]["count"] == 6973
    for key in ("messages", "start_ns", "end_ns", "duration_s", "joint_topic", "joint_names", "phases", "episode",
                "profile", "truth_topic"):
        assert b[key] == a[key], key
    r = CliRunner().invoke(main, ["inspect", str(flat)])
    ra = CliRunner().invoke(main, ["inspect", str(LOG)])
    assert r.exit_code == 0 and ra.exit_code == 0, r.output
    assert "WARNING" not in r.output and "56881 messages" in r.output.splitlines()[0]
    assert r.output.splitlines()[1:] == ra.output.splitlines()[1:]  # all but the file's name and size


def test_chunks_without_message_indexes_are_read_record_by_record_too(tmp_path):
    """A chunked file whose chunks carry no message index: the fast path finds no message of any topic in it (it
    read such a file as empty); it is read record by record, to the same trajectory."""
    log = rewrite(LOG, tmp_path / "no_index.mcap", index_types=IndexType.ALL & ~IndexType.MESSAGE)
    index = R.read_index(log)
    assert index.chunk_indexes and not index.chunked
    assert all(not ci.message_index_offsets for ci in index.chunk_indexes)
    assert_same_trajectory(load_trajectory(LOG), load_trajectory(log))


def test_a_truncated_unchunked_mcap_is_refused_in_one_line(flat, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = flat.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    r = CliRunner().invoke(main, ["replay", str(cut), "--seeds", "0", "--max-slots", SLOTS])
    assert r.exit_code == 1 and r.stdout == ""
    assert r.stderr == (f"error: cut.mcap is truncated or damaged ({cut} has no readable summary (truncated or "
                        f"corrupt MCAP: no footer at the end)); replay needs a complete file: `gsc-replay inspect "
                        f"{cut}` shows what is readable\n")
    r = CliRunner().invoke(main, ["inspect", str(cut)])
    assert r.exit_code == 3 and "WARNING: truncated or damaged" in r.output
    readable = inspect_log(cut)
    assert not readable["complete"] and 0 < readable["messages"] < 56881  # the messages before the cut


def test_damage_inside_an_unchunked_mcap_is_refused_in_one_line(flat, tmp_path):
    """Zeros over 64 kB in the middle of the messages (the file carries no data-section CRC, as the mcap
    library's Writer writes it by default): the records after them cannot be read; one line, no traceback, for
    replay and inspect alike."""
    bad = tmp_path / "bad.mcap"
    data = bytearray(flat.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 65536] = bytes(65536)
    bad.write_bytes(bytes(data))
    assert not R.read_index(bad).chunked  # the summary is intact: the damage is found reading the messages
    for args in (["replay", str(bad), "--seeds", "0", "--max-slots", SLOTS], ["inspect", str(bad)]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 1 and isinstance(r.exception, SystemExit) and r.stdout == "", r.output
        assert r.stderr.startswith("error: bad.mcap is damaged after message ") and r.stderr.count("\n") == 1, r.stderr
        why = "read record by record, as its indexes do not list every message): RecordLengthLimitExceeded"
        assert why in r.stderr, r.stderr
