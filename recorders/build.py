"""Build a dataset: record ``tasks x seeds`` episodes into a directory and write its manifest.

The recording half of ``gsc-replay dataset build`` (installed as ``gsc_replay.recorders.build``); reading and
verifying manifests stays in :mod:`gsc_replay.logs.dataset`, which this module uses and which never imports
the recorder. The recorded bytes and the manifest's layout are those the bundled dataset was made with.
"""

from __future__ import annotations

import os
from collections.abc import Callable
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


def build_dataset(
    out_dir: str | os.PathLike,
    tasks: list[str],
    seeds: list[int],
    force: bool = False,
    on_episode: OnEpisode | None = None,
    progress: Progress | None = None,
) -> dict:
    """Record ``tasks x seeds`` episodes into ``out_dir`` and write its manifest.

    An episode file that already exists and matches the manifest is kept (so an
    interrupted build resumes); ``force`` records everything again.

    Returns:
        The manifest.

    Raises:
        ConfigError: an unknown task or a bad seed (before anything is recorded).
    """
    for task in tasks:
        for seed in seeds:
            check_task_seed(task, seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    old = {e["file"]: e for e in load_manifest(out)["episodes"]} if (out / MANIFEST).exists() else {}
    episodes = []
    for task in tasks:
        for seed in seeds:
            name = episode_filename(task, seed)
            path = out / name
            prev = old.get(name)
            if not force and prev and path.exists() and sha256_file(path) == prev["sha256"]:
                episodes.append(prev)
                if on_episode:
                    on_episode(task, seed, path, None)
                continue
            _, outcome, n_slots = record_to_file(task, seed, path, force=True, progress=progress)
            meta = episode_metadata(read_index(path))
            episodes.append({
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
            })
            if on_episode:
                on_episode(task, seed, path, outcome)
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
        "episodes": episodes,
    }
    write_manifest(out, manifest)
    return manifest
