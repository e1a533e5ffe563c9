"""The bundled default dataset: complete, small, successful, and reproducible from its manifest."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.config import TASKS
from gsc_replay.errors import GscError
from gsc_replay.fsutil import LOCK_NAME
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
        assert path.stat().st_size == e["bytes"] <= 9_000_000  # readings and truth: 3.5-8.1 MB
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
    assert res.exit_code == 1 and "95 of 96 files do not match" in res.output  # only one was re-recorded


def test_parse_seeds():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("7,1-2,7") == [1, 2, 7]
    for bad in ("", "a", "3-1", "-2", "1,,2"):
        with pytest.raises(GscError):
            parse_seeds(bad)


def test_manifest_lists_episodes_in_tasks_x_seeds_order_whatever_order_they_finish():
    from gsc_replay.recorders.build import default_jobs, manifest_order  # noqa: PLC0415

    order = [(t, s) for t in ("pick_place", "push_pull") for s in (3, 0, 7)]
    finished = list(reversed(order))  # as parallel workers might report them
    entries = {ep: {"file": f"{ep[0]}_seed{ep[1]}.mcap"} for ep in finished}
    assert [e["file"] for e in manifest_order(order, entries)] == [f"{t}_seed{s}.mcap" for t, s in order]
    assert default_jobs(1) == 1 and default_jobs(0) == 1 and 1 <= default_jobs(100) <= 100


@pytest.mark.slow
def test_two_worker_build_gives_the_serial_builds_files_and_manifest(tmp_path):
    """Two spawned workers write the same episode files and the same manifest bytes as one process."""
    pytest.importorskip("pybullet")
    from gsc_replay.recorders.build import build_dataset  # noqa: PLC0415

    out = tmp_path / "ds"
    built = {}
    for jobs in (1, 2):
        finished: list[tuple[int, bool]] = []

        def note(task, seed, path, outcome, finished=finished):
            finished.append((seed, outcome is not None))

        build_dataset(out, ["pick_place"], [0, 1], force=True, jobs=jobs, on_episode=note)
        assert sorted(finished) == [(0, True), (1, True)]
        # the lock file of the writing command stays (removing it would race a second writer)
        built[jobs] = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.name != LOCK_NAME}
    assert sorted(built[1]) == ["manifest.json", "pick_place_seed0.mcap", "pick_place_seed1.mcap"]
    assert built[2] == built[1]
    bundled = {e["file"]: e["sha256"] for e in load_manifest(DEFAULT_DATASET)["episodes"]}
    assert all(sha256_file(out / name) == bundled[name] for name in built[2] if name != "manifest.json")


def test_a_second_build_into_a_dataset_adds_to_its_manifest(tmp_path):
    """Building seed 1 into a directory that holds seed 0 keeps seed 0 in the manifest (it used to shrink to
    this build's episodes); the manifest is written as each episode lands."""
    pytest.importorskip("pybullet")
    from gsc_replay.recorders.build import build_dataset  # noqa: PLC0415

    seen: list[list[str]] = []

    def note(task, seed, path, outcome):
        seen.append([e["file"] for e in load_manifest(tmp_path)["episodes"]])

    first = build_dataset(tmp_path, ["push_pull"], [0], jobs=1)
    second = build_dataset(tmp_path, ["push_pull"], [1], jobs=1, on_episode=note)
    assert seen == [["push_pull_seed1.mcap", "push_pull_seed0.mcap"]]  # on disk before the callback
    assert [e["file"] for e in second["episodes"]] == ["push_pull_seed1.mcap", "push_pull_seed0.mcap"]
    assert second["episodes"][1] == first["episodes"][0]
    assert all(r["ok"] for r in verify_dataset(tmp_path))
