"""Build a dataset: record ``tasks x seeds`` episodes into a directory and write its manifest.

The recording half of ``gsc-replay dataset build`` (installed as ``gsc_replay.recorders.build``); reading and
verifying manifests stays in :mod:`gsc_replay.logs.dataset`, which this module uses and which never imports
the recorder. The recorded bytes and the manifest's layout are those the bundled dataset was made with.

Episodes are recorded in ``jobs`` processes (this one and ``jobs - 1`` workers of the spawn context, so
that each worker starts its own PyBullet and nothing is inherited by fork). Each writes its file atomically
and returns the file's manifest entry; the manifest lists the entries in ``tasks x seeds`` order whatever
order they finish in, so a parallel build writes the same bytes as a serial one. With ``--executor ray`` each
episode is a Ray task of one CPU instead (:mod:`gsc_replay.executors`), recorded by the same function.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path

from gsc_replay import __version__, numerics
from gsc_replay.errors import GscError
from gsc_replay.executors import ExecutorConfig, WorkerPool, open_pool, unwrap
from gsc_replay.executors import running as running_pool
from gsc_replay.fsutil import lock_dir, remove_stale_temporaries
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
from gsc_replay.recorders.sensors import PROFILES, JointSensorProfile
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


def record_entry(task: str, seed: int, out_dir: str, progress: Progress | None = None,
                 joint_sensor: JointSensorProfile = PROFILES["franka"]) -> tuple[dict, object]:
    """Record one episode into ``out_dir`` (atomically) and return its manifest entry and outcome.

    A module-level function, so that a spawned worker can run it.
    """
    out = Path(out_dir)
    name = episode_filename(task, seed)
    path = out / name
    _, outcome, n_slots = record_to_file(task, seed, path, force=True, progress=progress,
                                         joint_sensor=joint_sensor)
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
        "sensor_profile": joint_sensor.name,
        "command": f"gsc-replay record --task {task} --seed {seed} --sensor-profile {joint_sensor.name} "
                   f"--out {out / name} --force",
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
    joint_sensor: JointSensorProfile = PROFILES["franka"],
    splits: dict[str, list[int]] | None = None,
    bundled: list[int] | None = None,
    executor: ExecutorConfig = ExecutorConfig(),
) -> dict:
    """Record ``tasks x seeds`` episodes into ``out_dir`` and write its manifest.

    An episode file that already exists and matches the manifest is kept, and the manifest is written
    as each episode lands, so that a killed build resumes where it stopped; ``force`` records everything
    again. Episodes of an earlier build into the same directory that this build does not cover stay in the
    manifest (after this build's); ``made_by.command`` is this build's.

    Args:
        jobs: worker processes; None: :func:`default_jobs` of the episodes to record. With
            one job (or one episode) the episodes are recorded in this process and
            ``progress`` is called per slot; with more, ``progress`` is not called and
            ``on_episode`` is called as each episode finishes.
        joint_sensor: the joint sensor profile of every episode.
        splits: split name -> seeds (e.g. train, validation, test); every seed in at most one; each
            entry then names its split (``"split"``), and a seed in none is an error.
        bundled: the seeds whose files are kept in the repository (``"bundled": true``); the others are
            recorded on demand by :func:`complete_dataset`. None: every entry is bundled.
        executor: where the episodes are recorded (``ray``: one Ray task each; ``jobs`` is then the CPUs of a
            Ray instance started here when no address is given); the bytes are the same.

    Returns:
        The manifest.

    Raises:
        ConfigError: an unknown task or a bad seed (before anything is recorded).
        LockedError: another build or completion is writing ``out_dir`` (its lock file names the pid).
        OutputWriteError: ``out_dir`` cannot be made or written.
    """
    for task in tasks:
        for seed in seeds:
            check_task_seed(task, seed)
    split_of = _split_of(seeds, splits)
    if jobs is not None and jobs < 1:
        raise ValueError(f"jobs must be >= 1, not {jobs}")
    out = Path(out_dir)
    # one writer per dataset directory: a second build (or `dataset complete`) is refused, naming the holder
    with lock_dir(out, "dataset build"):
        remove_stale_temporaries(out)  # .NAME.*.tmp of a killed build
        old = {e["file"]: e for e in load_manifest(out)["episodes"]} if (out / MANIFEST).exists() else {}
        order: list[Episode] = [(task, seed) for task in tasks for seed in seeds]
        entries: dict[Episode, dict] = {}
        todo: list[Episode] = []
        for task, seed in order:
            name = episode_filename(task, seed)
            path = out / name
            prev = old.get(name)
            if (not force and prev and path.exists() and sha256_file(path) == prev["sha256"]
                    and prev.get("sensor_profile", "franka") == joint_sensor.name):
                entries[task, seed] = prev
                if on_episode:
                    on_episode(task, seed, path, None)
            else:
                todo.append((task, seed))
        n_jobs = default_jobs(len(todo)) if jobs is None else min(jobs, max(1, len(todo)))
        # Episodes of an earlier build into this directory that this one does not cover stay in the manifest.
        names = {episode_filename(t, s) for t, s in order}
        kept = [e for name, e in old.items() if name not in names and (out / name).exists()]

        def annotate(seed: int, entry: dict) -> dict:
            entry = {k: v for k, v in entry.items() if k not in ("split", "bundled")}
            if split_of:
                entry["split"] = split_of[seed]
            entry["bundled"] = bundled is None or seed in bundled
            return entry

        command = (f"gsc-replay dataset build --out {out} --tasks {','.join(tasks)} --seeds {format_seed_set(seeds)} "
                   f"--sensor-profile {joint_sensor.name}")
        for name, ss in (splits or {}).items():
            command += f" --split {name}={format_seed_set(ss)}"
        if bundled is not None:
            command += f" --bundled {format_seed_set(bundled)}"

        def manifest_now() -> dict:
            return {
                "manifest_version": MANIFEST_VERSION,
                "description": "Episodes recorded by the gsc-replay PyBullet physical twin (1 kHz, ROS 2 MCAP, zstd).",
                "made_by": {
                    "gsc_replay": __version__,
                    "git_revision": git_revision(),
                    "packages": package_versions(),
                    "numerics": numerics.status().describe(),
                    "command": command,
                },
                "episodes": [annotate(int(e["seed"]), e) for e in manifest_order(order, entries)] + kept,
            }

        def done(ep: Episode, entry: dict, outcome: object) -> None:
            entries[ep] = entry
            write_manifest(out, manifest_now())  # as each episode lands: a killed build resumes from here
            if on_episode:
                on_episode(ep[0], ep[1], out / entry["file"], outcome)

        if executor.kind == "ray":
            if todo:
                _record_on_ray(todo, out, n_jobs, done, joint_sensor, executor)
        elif n_jobs <= 1:
            for ep in todo:
                done(ep, *record_entry(ep[0], ep[1], str(out), progress, joint_sensor))
        else:
            _record_parallel(todo, str(out), n_jobs, done, joint_sensor)
        manifest = manifest_now()
        write_manifest(out, manifest)
        return manifest


def _split_of(seeds: list[int], splits: dict[str, list[int]] | None) -> dict[int, str]:
    if not splits:
        return {}
    out: dict[int, str] = {}
    for name, ss in splits.items():
        for s in ss:
            if s in out:
                raise GscError(f"seed {s} is in two splits ({out[s]} and {name}); a seed belongs to one")
            out[s] = name
    missing = [s for s in seeds if s not in out]
    if missing:
        raise GscError(f"seed {missing[0]} is in no split; give every recorded seed one (--split NAME=SEEDS)")
    return out


def complete_dataset(directory: str | os.PathLike, jobs: int | None = None,
                     on_episode: OnEpisode | None = None) -> list[dict]:
    """Record every episode of a manifest whose file is missing (an unbundled part of a dataset), into the
    dataset's own directory, and check each against the manifest's sha256.

    Returns:
        The entries recorded (empty when every file is there).

    Raises:
        GscError: an entry's profile is not built in, or a recorded file does not match its manifest entry
            (the file is left under its name so that it can be compared, and named in the message).
    """
    out = Path(directory)
    manifest = load_manifest(out)
    if not [e for e in manifest["episodes"] if not (out / e["file"]).exists()]:
        return []
    with lock_dir(out, "dataset complete"):
        remove_stale_temporaries(out)
        return _complete_locked(out, load_manifest(out), jobs, on_episode)


def _complete_locked(out: Path, manifest: dict, jobs: int | None, on_episode: OnEpisode | None) -> list[dict]:
    todo = [e for e in manifest["episodes"] if not (out / e["file"]).exists()]
    for e in todo:
        if e.get("sensor_profile", "franka") not in PROFILES:
            raise GscError(f"{e['file']}: cannot re-record with sensor profile {e['sensor_profile']!r} (not "
                           f"built in: {', '.join(PROFILES)})")
    if not todo:
        return []
    recorded: list[dict] = []
    bad: list[str] = []

    def done(ep: Episode, entry: dict, outcome: object) -> None:
        want = next(e for e in todo if (e["task"], e["seed"]) == ep)
        recorded.append(entry)
        if entry["sha256"] != want["sha256"]:
            bad.append(entry["file"])
        if on_episode:
            on_episode(ep[0], ep[1], out / entry["file"], outcome)

    by_profile: dict[str, list[Episode]] = {}
    for e in todo:
        by_profile.setdefault(e.get("sensor_profile", "franka"), []).append((e["task"], int(e["seed"])))
    for name, eps in by_profile.items():
        n_jobs = default_jobs(len(eps)) if jobs is None else min(jobs, len(eps))
        if n_jobs <= 1:
            for ep in eps:
                done(ep, *record_entry(ep[0], ep[1], str(out), None, PROFILES[name]))
        else:
            _record_parallel(eps, str(out), n_jobs, done, PROFILES[name])
    if bad:
        raise GscError(mismatch_message(out, sorted(bad), manifest.get("made_by", {}).get("numerics")))
    return recorded


def mismatch_message(out: Path, bad: list[str], made_with: str | None = None) -> str:
    """One line for episodes recorded here that differ from their manifest: the likely cause, and what to do.

    Args:
        made_with: the manifest's ``made_by.numerics`` (None: a manifest older than portable numerics).
    """
    state = numerics.status()
    if made_with != "portable numerics":
        cause = (f"the manifest was made with {made_with}" if made_with else
                 "the manifest does not say it was made with portable numerics (an older build)")
        cause += ", so its bytes hold only on the CPU that made it"
    elif not state.portable:
        cause = f"this process computes with {state.describe()}, so its recordings hold only on this kind of CPU"
    else:
        cause = ("this process computes with portable numerics, so the manifest was made by another build "
                 "(another revision, package versions other than constraints.txt's, or native numerics)")
    shown = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
    return (f"{len(bad)} recorded episode(s) of {out} differ from the manifest's sha256 ({shown}); {cause}. "
            f"`gsc-replay dataset verify {out}` says where each differs; nothing was overwritten, and the "
            f"episodes stay for a look. To use this machine's recordings instead, re-make the manifest with the "
            f"command in its made_by.command and --force")


def manifest_order(order: list[Episode], entries: dict[Episode, dict]) -> list[dict]:
    """The manifest's episode list: the entries so far in ``tasks x seeds`` order, whatever order they came in."""
    return [entries[ep] for ep in order if ep in entries]


def _record_on_ray(todo: list[Episode], out: Path, n_jobs: int, done: Callable[[Episode, dict, object], None],
                   joint_sensor: JointSensorProfile, executor: ExecutorConfig) -> None:
    """Record ``todo`` as Ray tasks (one CPU each; a task whose worker dies is recorded again by Ray), calling
    ``done`` as each finishes. The first error cancels the others and is raised as the recorder raised it."""
    pool = open_pool(executor, n_jobs, out=out, modules=["gsc_replay.recorders.build"], extra="sim")
    with running_pool(pool):
        running = {pool.submit(record_entry, t, s, str(out), None, joint_sensor, name=f"record {t} seed {s}"): (t, s)
                   for t, s in todo}
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                ep = running.pop(fut)
                try:
                    entry, outcome = fut.result()
                except Exception as exc:  # noqa: BLE001 - re-raised as the recorder's own exception
                    raise unwrap(exc) from None
                done(ep, entry, outcome)


def _record_parallel(todo: list[Episode], out: str, n_jobs: int,
                     done: Callable[[Episode, dict, object], None],
                     joint_sensor: JointSensorProfile = PROFILES["franka"]) -> None:
    """Record ``todo`` in ``n_jobs`` processes: ``n_jobs - 1`` spawned workers and this one.

    The workers take episodes from the front of the queue; this process, whose imports are
    already loaded while a worker is still starting, takes them from the back, as long as no
    worker has started them. ``done`` is called as each finishes. The first error cancels the
    episodes not started and is raised here once the running ones end (their files are
    complete: each is written atomically).
    """
    with WorkerPool(n_jobs - 1) as pool:  # spawned workers that die with this process
        queued = [(pool.submit(record_entry, t, s, out, None, joint_sensor), (t, s)) for t, s in todo]
        running: dict[Future, Episode] = dict(queued)
        try:
            for fut, ep in reversed(queued):
                if not fut.cancel():  # a worker has it, and so every episode before it
                    break
                del running[fut]
                done(ep, *record_entry(ep[0], ep[1], out, None, joint_sensor))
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
