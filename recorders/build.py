"""Build a dataset: record ``tasks x seeds`` episodes into a directory and write its manifest.

The recording half of ``gsc-replay dataset build`` (installed as ``gsc_replay.recorders.build``); reading and
verifying manifests stays in :mod:`gsc_replay.logs.dataset`, which this module uses and which never imports
the recorder. The recorded bytes and the manifest's layout are those the bundled dataset was made with.

Episodes are recorded in ``jobs`` processes (this one and ``jobs - 1`` workers of the spawn context, so
that each worker starts its own PyBullet and nothing is inherited by fork). Each writes its file atomically
and returns the file's manifest entry; the manifest lists the entries in ``tasks x seeds`` order whatever
order they finish in, so a parallel build writes the same bytes as a serial one.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path

from gsc_replay import __version__
from gsc_replay.logs.dataset import (
    MANIFEST,
    MANIFEST_VERSION,
    episode_filename,
    load_manifest,
    sha256_file,
    write_manifest,
)
from gsc_replay.logs.mcap_reader import episode_metadata, read_index
from gsc_replay.provenance import git_revision, package_versions
from gsc_replay.recorders.record import check_task_seed, record_to_file
from gsc_replay.seedset import format_seed_set

Progress = Callable[[int, int], None]
OnEpisode = Callable[[str, int, Path, object], None]
Episode = tuple[str, int]


def default_jobs(n_episodes: int) -> int:
    """The number of CPUs this process may use, at most ``n_episodes`` (and at least 1)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, n_episodes))


def record_entry(task: str, seed: int, out_dir: str, progress: Progress | None = None) -> tuple[dict, object]:
    """Record one episode into ``out_dir`` (atomically) and return its manifest entry and outcome.

    A module-level function, so that a spawned worker can run it.
    """
    out = Path(out_dir)
    name = episode_filename(task, seed)
    path = out / name
    _, outcome, n_slots = record_to_file(task, seed, path, force=True, progress=progress)
    meta = episode_metadata(read_index(path))
    entry = {
        "file": name,
        "task": task,
        "seed": seed,
        "n_slots": n_slots,
        "duration_s": n_slots / 1000.0,
        "success": bool(outcome.success),
        "success_detail": meta.get("success_detail", ""),
        "bytes": path.stat().st_size,
        "sha256": sha256_file(path),
        "command": f"gsc-replay record --task {task} --seed {seed} --out {out / name} --force",
    }
    return entry, outcome


def build_dataset(
    out_dir: str | os.PathLike,
    tasks: list[str],
    seeds: list[int],
    force: bool = False,
    on_episode: OnEpisode | None = None,
    progress: Progress | None = None,
    jobs: int | None = None,
) -> dict:
    """Record ``tasks x seeds`` episodes into ``out_dir`` and write its manifest.

    An episode file that already exists and matches the manifest is kept (so an
    interrupted build resumes); ``force`` records everything again.

    Args:
        jobs: worker processes; None: :func:`default_jobs` of the episodes to record. With
            one job (or one episode) the episodes are recorded in this process and
            ``progress`` is called per slot; with more, ``progress`` is not called and
            ``on_episode`` is called as each episode finishes.

    Returns:
        The manifest.

    Raises:
        ConfigError: an unknown task or a bad seed (before anything is recorded).
    """
    for task in tasks:
        for seed in seeds:
            check_task_seed(task, seed)
    if jobs is not None and jobs < 1:
        raise ValueError(f"jobs must be >= 1, not {jobs}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    old = {e["file"]: e for e in load_manifest(out)["episodes"]} if (out / MANIFEST).exists() else {}
    order: list[Episode] = [(task, seed) for task in tasks for seed in seeds]
    entries: dict[Episode, dict] = {}
    todo: list[Episode] = []
    for task, seed in order:
        name = episode_filename(task, seed)
        path = out / name
        prev = old.get(name)
        if not force and prev and path.exists() and sha256_file(path) == prev["sha256"]:
            entries[task, seed] = prev
            if on_episode:
                on_episode(task, seed, path, None)
        else:
            todo.append((task, seed))
    n_jobs = default_jobs(len(todo)) if jobs is None else min(jobs, max(1, len(todo)))

    def done(ep: Episode, entry: dict, outcome: object) -> None:
        entries[ep] = entry
        if on_episode:
            on_episode(ep[0], ep[1], out / entry["file"], outcome)

    if n_jobs <= 1:
        for ep in todo:
            done(ep, *record_entry(ep[0], ep[1], str(out), progress))
    else:
        _record_parallel(todo, str(out), n_jobs, done)
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "description": "Episodes recorded by the gsc-replay PyBullet physical twin (1 kHz, ROS 2 MCAP, zstd).",
        "made_by": {
            "gsc_replay": __version__,
            "git_revision": git_revision(),
            "packages": package_versions(),
            "command": f"gsc-replay dataset build --out {out} --tasks {','.join(tasks)} "
                       f"--seeds {format_seed_set(seeds)}",
        },
        "episodes": manifest_order(order, entries),
    }
    write_manifest(out, manifest)
    return manifest


def manifest_order(order: list[Episode], entries: dict[Episode, dict]) -> list[dict]:
    """The manifest's episode list: the entries in ``tasks x seeds`` order, whatever order they came in."""
    return [entries[ep] for ep in order]


def _record_parallel(todo: list[Episode], out: str, n_jobs: int,
                     done: Callable[[Episode, dict, object], None]) -> None:
    """Record ``todo`` in ``n_jobs`` processes: ``n_jobs - 1`` spawned workers and this one.

    The workers take episodes from the front of the queue; this process, whose imports are
    already loaded while a worker is still starting, takes them from the back, as long as no
    worker has started them. ``done`` is called as each finishes. The first error cancels the
    episodes not started and is raised here once the running ones end (their files are
    complete: each is written atomically).
    """
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=n_jobs - 1, mp_context=ctx) as pool:
        queued = [(pool.submit(record_entry, t, s, out), (t, s)) for t, s in todo]
        running: dict[Future, Episode] = dict(queued)
        try:
            for fut, ep in reversed(queued):
                if not fut.cancel():  # a worker has it, and so every episode before it
                    break
                del running[fut]
                done(ep, *record_entry(ep[0], ep[1], out))
            while running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    ep = running.pop(fut)
                    entry, outcome = fut.result()
                    done(ep, entry, outcome)
        except BaseException:
            for fut in running:
                fut.cancel()
            raise
