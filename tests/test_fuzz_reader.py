"""The reader under hostile input: fuzzed logs are read or refused in one line (and, when read, read as their
original unless no CRC shows the damage), CRCs are verified, declared sizes and decompression are bounded, a log
repeating a large /robot_description is read in bounded memory, and invalid UTF-8 in a message is a one-line
error.

The harness (mutations of real logs, and what each mutant must pass) is :mod:`tests.fixtures.mcap_mutants`;
``python -m benchmarks.run --only fuzz`` runs 10 000 of its mutants.
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
from collections import Counter

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gsc_replay.cli import main
from gsc_replay.errors import LogFormatError
from gsc_replay.logs import cdr
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import load_trajectory
from tests.conftest import REPO
from tests.fixtures import mcap_mutants as M

LOG = REPO / "datasets" / "default" / "push_pull_seed0.mcap"
_LOG_BYTES = M.with_data_crc(LOG.read_bytes(), crc=False)
"""The log as a writer without a data section CRC writes it: these tests check the chunk-level checks that such a
log meets; this toolkit's own logs carry the CRC and are refused by it first
(``test_the_data_section_crc_is_verified_where_present``)."""
_META = R.episode_metadata(R.read_index(LOG))
N_SLOTS = int(_META["n_slots"])
N_JOINT_STATES = N_SLOTS - int(_META.get("joint_states_missing", 0))
N_CHUNKS = len(R.read_index(LOG).chunk_indexes)
N_PER_KIND = 28


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz_bases")
    return {name: M.parse_layout(data) for name, data in M.base_logs(tmp).items()}


@pytest.fixture(scope="module")
def originals(bases, tmp_path_factory):
    """What inspect and replay's reader make of each intact base log (what an accepted mutant must give)."""
    path = tmp_path_factory.mktemp("fuzz_originals") / "original.mcap"
    out = {}
    for name, lay in bases.items():
        path.write_bytes(lay.data)
        out[name] = M.run_mutant(path)
        assert not out[name].refused and out[name].trajectory, name
    return out


class _HypothesisChooser:
    def __init__(self, data: st.DataObject) -> None:
        self.data = data

    def choice(self, options):
        return options[self.data.draw(st.integers(0, len(options) - 1))]

    def integer(self, lo: int, hi: int) -> int:
        return self.data.draw(st.integers(lo, hi))


def _chunk_of(index: R.LogIndex, topic: str, k: int = 0):
    cid = index.channel_for(topic).id
    return [ci for ci in index.chunk_indexes if cid in ci.message_index_offsets][k]


def _record_at(lay: M.Layout, start: int) -> M.Record:
    return next(r for r in lay.records if r.start == start)


@pytest.mark.parametrize("kind", sorted(M.MUTATIONS))
def test_fuzzed_logs_are_read_or_refused_with_a_one_line_error(bases, originals, tmp_path, kind):
    """Structured mutants of three real logs, of each kind (10 x 28 = 280 in all), each through `inspect`
    (the CLI) and replay's reader: read, or refused with the toolkit's own one-line error; no traceback,
    no hang (20 s each). A mutant that is read must read as its original does (inspect's report and every field
    of the trajectory a replay computes from) unless no CRC of the file shows its damage (`M.judge`): read with
    other values while a CRC does not match is a silent wrong answer, and fails the test."""
    path = tmp_path / "mutant.mcap"
    seen: Counter = Counter()
    silent: list[str] = []

    @settings(max_examples=N_PER_KIND, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(base=st.sampled_from(sorted(bases)), data=st.data())
    def one_mutant(base, data):
        _, mutant = M.mutate(bases[base], _HypothesisChooser(data), kind)
        path.write_bytes(mutant.data)
        outcome = M.run_mutant(path)  # raises (failing the test) on a traceback, a hang or a bad CLI line
        verdict, what = M.judge(bases[base], originals[base], mutant, outcome)
        seen[verdict] += 1
        seen[f"{base}:{verdict}"] += 1
        if verdict == "silent":
            silent.append(f"{base}: {what}")

    one_mutant()
    print(kind, dict(seen))
    assert not silent, "\n".join(silent)
    assert seen["refused"] + seen["same"] + seen["undetectable"] >= N_PER_KIND - 3  # hypothesis may stop short
    if kind == "flip_head":
        # without a data section CRC (a writer may leave it 0) the episode metadata has no CRC: a flip there is
        # read with other metadata; with one (as this toolkit writes its logs), every flip in these records is
        # refused
        assert seen["recorded+data_crc:refused"] >= 1 and not seen["recorded+data_crc:undetectable"], seen
    else:
        assert seen["refused"] >= N_PER_KIND // 2, seen  # most damage lands where inspect or replay reads


def test_flips_in_the_first_records_are_refused_where_the_data_crc_covers_them(bases, originals, tmp_path):
    """A bit flipped at 10 places spread evenly over a log's first records (header, episode metadata, the first
    chunk's fields, its message indexes), in a log with a data section CRC: each is refused or reads as the
    original; none is read with other values (without the data CRC check, most are: the metadata has no other
    CRC)."""
    lay = bases["recorded+data_crc"]
    places = [a + (b - a) * i // 5 for a, b in M.head_region(lay) for i in range(5)]
    path = tmp_path / "flip.mcap"
    seen: Counter = Counter()
    for k in places:
        out = bytearray(lay.data)
        out[k] ^= 0x01
        mutant = M.Mutant(bytes(out), f"bit 0 flipped at byte {k}")
        path.write_bytes(mutant.data)
        verdict, what = M.judge(lay, originals["recorded+data_crc"], mutant, M.run_mutant(path))
        assert verdict in ("refused", "same"), what
        seen[verdict] += 1
    assert seen["refused"] >= 7, seen


def test_a_silent_wrong_answer_is_told_from_damage_no_crc_shows(bases, originals, tmp_path):
    """The judge itself: a flip in a chunk's compressed data read as it is (a reader that skips the chunk CRC),
    and a flip in the metadata of a log with and without a data section CRC."""
    lay = bases["recorded"]
    path = tmp_path / "m.mcap"
    meta = lay.of("metadata")[0]
    k = lay.data.index(b"push_pull", meta.start)  # the task's name in the episode metadata
    out = bytearray(lay.data)
    out[k] ^= 0x01
    flipped = M.Mutant(bytes(out), f"bit flipped at byte {k}, the metadata's task name")
    path.write_bytes(flipped.data)
    verdict, what = M.judge(lay, originals["recorded"], flipped, M.run_mutant(path))
    assert verdict == "undetectable" and "trajectory.metadata" in what  # no CRC covers it: a known limit
    assert M.crc_failures(lay, flipped.data) == []
    with_crc = bases["recorded+data_crc"]
    out = bytearray(with_crc.data)
    out[k] ^= 0x01
    path.write_bytes(bytes(out))
    assert M.crc_failures(with_crc, bytes(out)) == ["the data section's CRC"]
    assert M.run_mutant(path).refused  # the reader checks the data section CRC
    # a read that differs where a chunk CRC does not match: the judge calls it silent
    rec = _record_at(lay, _chunk_of(R.read_index(LOG), "/joint_states", 1).chunk_start_offset)
    damaged = M.Mutant(_crc_only_flip(lay, rec), "a byte of a chunk's zstd data")
    assert M.crc_failures(lay, damaged.data) == [f"the CRC of the chunk at byte {rec.start}"]
    changed = M.Outcome(0, None, None, originals["recorded"].inspect_output,
                        {**originals["recorded"].trajectory, "q": "other"})
    assert M.judge(lay, originals["recorded"], damaged, changed) == (
        "silent", "a byte of a chunk's zstd data: read with trajectory.q changed, though the CRC of the chunk at "
                  f"byte {rec.start} does not match")


def _crc_only_flip(lay: M.Layout, rec: M.Record) -> bytes:
    """The log with one byte of the chunk's compressed data changed such that it still decompresses to the
    declared size: only the CRC can tell (a literal byte of the zstd frame)."""
    import zstandard  # noqa: PLC0415 - only this helper decompresses by hand

    at, n = rec.fields["records"]
    want = struct.unpack_from("<Q", lay.data, rec.fields["uncompressed_size"][0])[0]
    for k in range(at + n // 2, at + n):
        out = bytearray(lay.data)
        out[k] ^= 0x20
        try:
            got = zstandard.ZstdDecompressor().decompress(bytes(out[at : at + n]), max_output_size=want)
        except zstandard.ZstdError:
            continue
        if len(got) == want:
            return bytes(out)
    raise AssertionError("no byte of the frame decompresses after a flip")


def test_a_chunk_crc_mismatch_names_the_chunk_and_its_time_range(tmp_path):
    index = R.read_index(LOG)
    ci = _chunk_of(index, "/joint_states", 2)
    lay = M.parse_layout(_LOG_BYTES)
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(_crc_only_flip(lay, _record_at(lay, ci.chunk_start_offset)))
    k = index.chunk_indexes.index(ci) + 1
    t0 = index.chunk_indexes[0].message_start_time
    a, b = ci.message_start_time, ci.message_end_time
    assert (a - t0, b - t0) == (2_000_000_000, 2_999_000_000)  # the third second of the log
    expected = re.escape(f"flipped.mcap: chunk {k} of {len(index.chunk_indexes)} at byte {ci.chunk_start_offset} "
                         f"(/joint_states; log time 2.000 s to 2.999 s, {a} to {b} ns) is corrupt: the CRC32 of "
                         "its records is ") + r"0x[0-9a-f]{8} but the chunk says 0x[0-9a-f]{8}"
    with pytest.raises(LogFormatError, match=f"^{expected}$"):
        R.read_joint_states(bad)
    for command in (["inspect", str(bad)], ["replay", str(bad), "--seeds", "0"]):
        r = CliRunner().invoke(main, command)
        assert r.exit_code == 1, r.output
        assert re.fullmatch(f"error: {expected}\n", r.stderr), r.stderr
    assert R.read_joint_states(LOG).position.shape == (N_JOINT_STATES, 9)  # the intact log still reads


def test_any_damaged_chunk_is_refused_with_its_name_and_time_range(tmp_path):
    """A flip that breaks the zstd frame itself is refused too, naming the same chunk."""
    index = R.read_index(LOG)
    ci = _chunk_of(index, "/joint_states", 1)
    data = bytearray(_LOG_BYTES)
    lay = M.parse_layout(bytes(data))
    at, _ = _record_at(lay, ci.chunk_start_offset).fields["records"]
    data[at + 4] ^= 0xFF  # the zstd frame header
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match=rf"^broken.mcap: chunk \d+ of {N_CHUNKS} at byte {ci.chunk_start_offset} "
                                             r"\(/joint_states; log time 1.000 s to 1.999 s, .*\) is corrupt: its zstd "
                                             r"data do not decompress \(ZstdError: .*\)$"):
        load_trajectory(bad)


def test_the_data_section_crc_is_verified_where_present(tmp_path):
    data = M.with_data_crc(_LOG_BYTES)
    good = tmp_path / "with_crc.mcap"
    good.write_bytes(data)
    assert load_trajectory(good).n_slots == N_SLOTS  # a correct CRC is accepted
    lay = M.parse_layout(data)
    mi = lay.of("message_index")[3]  # outside every chunk: only the data section CRC covers it
    out = bytearray(data)
    out[mi.fields["entry0_time"][0]] ^= 0x01
    bad = tmp_path / "bad_crc.mcap"
    bad.write_bytes(bytes(out))
    data_end = lay.of("data_end")[0].start
    with pytest.raises(LogFormatError, match=rf"^bad_crc.mcap: the data section \(bytes 0-{data_end}: chunks and "
                                             r"message indexes\) is corrupt: its CRC32 is 0x[0-9a-f]{8} but the "
                                             r"data-end record says 0x[0-9a-f]{8}$"):
        R.read_index(bad)
    # without the data CRC, the same damage is caught where the index meets its chunk
    plain = tmp_path / "no_crc.mcap"
    out = bytearray(_LOG_BYTES)
    out[M.parse_layout(bytes(out)).of("message_index")[3].fields["entry0_time"][0]] ^= 0x01
    plain.write_bytes(bytes(out))
    r = CliRunner().invoke(main, ["replay", str(plain), "--seeds", "0"])
    assert r.exit_code == 1
    assert "does not match the messages in it" in r.stderr and len(r.stderr.splitlines()) == 1


def test_the_summary_crc_and_chunk_index_bounds_are_checked(tmp_path):
    data = _LOG_BYTES
    lay = M.parse_layout(data)
    cix = lay.of("chunk_index")[5]
    out = bytearray(data)
    at, _ = cix.fields["chunk_start_offset"]
    out[at : at + 8] = (len(data) * 4).to_bytes(8, "little")
    bad = tmp_path / "offset.mcap"
    bad.write_bytes(bytes(out))
    with pytest.raises(LogFormatError, match=r"^offset.mcap: the summary section \(bytes \d+-\d+: chunk indexes, "
                                             r"channels, statistics\) is corrupt: its CRC32 is 0x"):
        R.read_index(bad)
    out[lay.footer.fields["summary_crc"][0] : lay.footer.fields["summary_crc"][0] + 4] = bytes(4)
    bad.write_bytes(bytes(out))
    with pytest.raises(LogFormatError,
                       match=rf"chunk index \d+ of {N_CHUNKS} puts its chunk at bytes {len(data) * 4}-\d+, "
                                             rf"outside the file's {len(data)} bytes; the index is corrupt$"):
        R.read_index(bad)


def test_declared_sizes_and_bombs_are_refused_before_allocating(tmp_path):
    """A 33 kB zstd frame of 1 GiB (size in its header or not), an lz4 frame of 32 MiB, and sizes or counts
    of 2**40 and more: each refused with its reason, by inspect and by replay's reader."""
    lay = M.parse_layout(_LOG_BYTES)
    index = R.read_index(LOG)
    rec = _record_at(lay, _chunk_of(index, "/joint_states", 1).chunk_start_offset)
    orig = struct.unpack_from("<Q", lay.data, rec.fields["uncompressed_size"][0])[0]
    cases = {
        "zstd": (orig, r"its zstd frame holds 1073741824 bytes but the chunk declares \d+"),
        "zstd-nosize": (orig, r"its zstd data do not decompress \(ZstdError: .*\)"),
        "lz4": (orig, rf"its lz4 frame holds more than the {orig} bytes the chunk declares"),
    }
    for kind, (declared, why) in cases.items():
        path = tmp_path / f"{kind}.mcap"
        data = M.put_bomb(lay, rec, kind, declared, zero_crc=True)
        assert data is not None
        path.write_bytes(data)
        with pytest.raises(LogFormatError, match=rf"chunk \d+ of {N_CHUNKS} at byte {rec.start} .* is corrupt: {why}$"):
            load_trajectory(path)
        r = CliRunner().invoke(main, ["inspect", str(path)])
        assert r.exit_code == 1 and len(r.stderr.splitlines()) == 1, r.stderr
    path = tmp_path / "huge.mcap"
    path.write_bytes(M.put_bomb(lay, rec, "zstd", 1 << 40, zero_crc=True) or b"")
    with pytest.raises(LogFormatError, match=r"is corrupt: it declares 1099511627776 bytes uncompressed, more than "
                                             rf"the reader's limit of {R.MAX_CHUNK_BYTES} bytes$"):
        load_trajectory(path)
    # a statistics count of 2**60 (summary CRC zeroed so that the count is believed) allocates nothing
    out = bytearray(lay.data)
    stats = lay.of("statistics")[0]
    for name, (at, width) in stats.fields.items():
        if name.startswith("channel_count") and width == 8:
            out[at : at + 8] = (1 << 60).to_bytes(8, "little")
    out[lay.footer.fields["summary_crc"][0] : lay.footer.fields["summary_crc"][0] + 4] = bytes(4)
    path.write_bytes(bytes(out))
    assert R.read_joint_states(path).position.shape == (N_JOINT_STATES, 9)


_MEMORY_CHILD = """
import json, resource, sys, tempfile
from pathlib import Path
from tests.fixtures import mcap_mutants as M
tmp = Path(tempfile.mkdtemp())
lay = M.parse_layout(M.base_logs(tmp)["recorded"])
from gsc_replay.logs import mcap_reader as R
index = R.read_index(M.DEFAULT_LOG)
joints = {ci.chunk_start_offset for ci in index.chunk_indexes
          if index.channel_for("/joint_states").id in ci.message_index_offsets}
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
outcomes = []
for rec in [r for r in lay.of("chunk") if r.start in joints][:8]:
    for kind, declared in (("zstd", 1 << 30), ("zstd", 255 << 20), ("zstd-nosize", 255 << 20), ("lz4", 255 << 20),
                           ("zstd-64m", 64 << 20)):
        data = M.put_bomb(lay, rec, kind, declared, zero_crc=True)
        if data is None:
            continue
        path = tmp / "bomb.mcap"
        path.write_bytes(data)
        outcomes.append(M.run_mutant(path).refused)
print(json.dumps({"cases": len(outcomes), "refused": sum(outcomes), "rss_before_kb": before,
                  "peak_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def test_bombs_stay_in_bounded_memory():
    """Up to five bombs in each of eight /joint_states chunks (those a 33 kB frame fits in), all refused: the process
    peaks far below the 1.5 GB of the issue's bound (the old reader took 1 GiB for one zstd frame declaring
    1 GiB), in a fresh interpreter so that the peak is this test's."""
    r = subprocess.run([sys.executable, "-c", _MEMORY_CHILD], capture_output=True, text=True, timeout=600,
                       cwd=REPO, check=False)
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout.strip().splitlines()[-1])
    assert fig["cases"] >= 25  # a frame is only put where it fits inside the chunk record
    assert fig["refused"] == fig["cases"]
    assert fig["peak_rss_kb"] < 1_000_000, fig  # kB: under 1 GB with 255 MiB chunks decompressed
    assert fig["peak_rss_kb"] - fig["rss_before_kb"] < 2 * R.MAX_CHUNK_BYTES // 1024 + 200_000, fig


def with_robot_descriptions(src, dst, payload: bytes, count: int) -> None:
    """``src`` (an MCAP log) written again by the mcap library's writer with ``count`` more ``/robot_description``
    messages carrying ``payload``, each in a chunk of its own (they are larger than the writer's chunks)."""
    from mcap.reader import make_reader  # noqa: PLC0415 - only this helper copies a log
    from mcap.writer import CompressionType, Writer  # noqa: PLC0415

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        w = Writer(f_out, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        first: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                             schema_ids.get(channel.schema_id, 0), channel.metadata)
            first.setdefault(channel.topic, channel_ids[channel.id])
            w.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time,
                          message.sequence)
            if channel.topic == T.TOPIC_ROBOT_DESCRIPTION:
                for k in range(count):
                    w.add_message(first[channel.topic], message.log_time + k + 1, payload, message.log_time, k + 1)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.finish()


_ROBOT_DESCRIPTION_CHILD = """
import sys
from pathlib import Path
from click.testing import CliRunner
from gsc_replay.cli import main

def hwm_mb():
    fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines())
    return int(fields["VmHWM"].split()[0]) / 1024

def run(log, out):
    replay = ["replay", log, "--seeds", "0", "--variant", "wired", "--max-slots", "200", "--threads", "1"]
    for args in (["inspect", log], replay, [*replay, "--mcap-out", out, "--force"]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 0, (args, r.output)

run(sys.argv[1], sys.argv[3] + "/intact-replay.mcap")  # the intact log: the imports and the replay's own peak
before = hwm_mb()
Path("/proc/self/clear_refs").write_text("5")  # the peak from here on
run(sys.argv[2], sys.argv[3] + "/urdfs-replay.mcap")
print(before, hwm_mb())
"""


def test_many_large_robot_descriptions_are_not_all_decoded(tmp_path):
    """The recorded log with 64 more /robot_description messages of 8 MiB each (512 MiB in all, a zstd chunk
    each, the file still under 6 MB): inspect, replay and replay --mcap-out read it, and decode only the first URDF, so
    the peak stays near the intact log's (decoding every one takes gigabytes, a MemoryError on a smaller
    machine)."""
    from gsc_replay import robot  # noqa: PLC0415 - the Panda's URDF, padded below

    urdf = robot.urdf_text()
    pad = "<!--" + "x" * (8 * 2**20 - len(urdf) - 7) + "-->"
    big = cdr.encode_string(urdf.replace("<robot", pad + "<robot", 1))
    log = tmp_path / "urdfs.mcap"
    with_robot_descriptions(LOG, log, big, 64)
    assert log.stat().st_size < 6_000_000  # the intact log is 4.5 MB (with its truth topic)
    r = subprocess.run([sys.executable, "-c", _ROBOT_DESCRIPTION_CHILD, str(LOG), str(log), str(tmp_path)],
                       capture_output=True,
                       text=True, timeout=600, cwd=REPO, check=False)
    assert r.returncode == 0, r.stderr
    before_mb, peak_mb = map(float, r.stdout.split())
    print(f"log {log.stat().st_size / 1e6:.2f} MB; peak RSS {before_mb:.0f} MB on the intact log, {peak_mb:.0f} MB "
          "on this one")
    assert peak_mb < before_mb + 200, (before_mb, peak_mb)


def test_invalid_utf8_in_a_cdr_string_is_a_one_line_error(tmp_path):
    layout = cdr.encode_joint_state(5, "base", ["panda_joint1", "panda_joint2"], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0])
    payload = bytearray(layout.template)
    k = bytes(payload).index(b"panda_joint2")
    payload[k + 5] = 0xFF
    with pytest.raises(LogFormatError, match=r"^a string in a message is not valid UTF-8 \(invalid start byte at "
                                             r"byte 5 of b'panda\\xffjoint2'\)$"):
        cdr.decode_joint_state(bytes(payload))
    # a phase label with a byte that is not UTF-8, in a log whose CRCs are all valid
    index = R.read_index(LOG)
    lay = M.parse_layout(_LOG_BYTES)
    rec = _record_at(lay, _chunk_of(index, "/task/phase").chunk_start_offset)
    label = M.chunk_records(lay, rec).index(b"reach")  # the first message's label

    def edit(r: bytearray) -> None:
        r[label] = 0xC3  # a two-byte sequence's lead with no continuation after it

    data = M.rewrite_chunk(lay, rec, edit)
    assert data is not None
    bad = tmp_path / "phase.mcap"
    bad.write_bytes(data)
    for command in (["inspect", str(bad)], ["replay", str(bad), "--seeds", "0"]):
        r = CliRunner().invoke(main, command)
        assert r.exit_code == 1, r.output
        lines = r.stderr.splitlines()
        assert len(lines) == 1 and "not valid UTF-8" in lines[0] and lines[0].startswith("error: "), r.stderr
        assert r.exception is None or isinstance(r.exception, SystemExit)


def test_a_message_index_time_past_2262_is_one_line_not_a_numpy_warning(tmp_path):
    """Found by the 10 000-mutant run: a message index time of 2**63 or more (outside every CRC) wrapped to a
    negative int64 and inspect's time statistics printed an overflow warning above its error line."""
    data = bytearray(_LOG_BYTES)
    mi = M.parse_layout(bytes(data)).of("message_index")[0]
    at, _ = mi.fields["entry0_time"]
    data[at + 7] = 0xFF
    bad = tmp_path / "time.mcap"
    bad.write_bytes(bytes(data))
    r = CliRunner().invoke(main, ["inspect", str(bad)])
    assert r.exit_code == 1
    assert re.fullmatch(rf"error: the message index at byte {mi.start} holds a log time past 2\*\*63 ns "
                        r"\(year 2262\)\n", r.stderr), r.stderr
