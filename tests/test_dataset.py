"""The bundled default dataset: complete, small, successful, and reproducible from its manifest."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.config import TASKS
from gsc_replay.errors import GscError
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs.dataset import load_manifest, parse_seeds, sha256_file, verify_dataset
from tests.conftest import DEFAULT_DATASET


def test_manifest_covers_every_task_with_five_seeds():
    m = load_manifest(DEFAULT_DATASET)
    for task in TASKS:
        eps = [e for e in m["episodes"] if e["task"] == task]
        assert len({e["seed"] for e in eps}) >= 5
        assert all(e["success"] for e in eps)
    for e in m["episodes"]:
        path = DEFAULT_DATASET / e["file"]
        assert path.stat().st_size == e["bytes"] <= 3_000_000
        assert e["command"].startswith("gsc-replay record --task ")
        meta = R.episode_metadata(R.read_index(path))
        assert meta["task"] == e["task"] and int(meta["seed"]) == e["seed"]
        assert all(ci.compression == "zstd" for ci in R.read_index(path).chunk_indexes)
    assert m["made_by"]["command"].startswith("gsc-replay dataset build")


def test_files_match_their_sha256():
    assert all(r["ok"] for r in verify_dataset(DEFAULT_DATASET))


def test_re_recording_reproduces_a_bundled_file(tmp_path):
    """The manifest's command, run again, gives the same bytes."""
    pytest.importorskip("pybullet")
    entry = next(e for e in load_manifest(DEFAULT_DATASET)["episodes"] if e["file"] == "pick_place_seed0.mcap")
    out = tmp_path / entry["file"]
    r = CliRunner().invoke(main, ["record", "--task", "pick_place", "--seed", "0", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert sha256_file(out) == entry["sha256"]
    res = CliRunner().invoke(main, ["dataset", "verify", str(tmp_path), "--manifest",
                                    str(DEFAULT_DATASET / "manifest.json")])
    assert res.exit_code == 1 and "14 of 15 files do not match" in res.output  # only one was re-recorded


def test_parse_seeds():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("7,1-2,7") == [1, 2, 7]
    for bad in ("", "a", "3-1", "-2", "1,,2"):
        with pytest.raises(GscError):
            parse_seeds(bad)
