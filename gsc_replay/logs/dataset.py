"""Datasets of recorded episodes: a directory of MCAP files and a ``manifest.json`` saying how each was made."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable

from gsc_replay.errors import GscError, LogFormatError
from gsc_replay.fsutil import atomic_write

MANIFEST = "manifest.json"
MANIFEST_VERSION = 1


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def episode_filename(task: str, seed: int) -> str:
    return f"{task}_seed{seed}.mcap"


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON atomically (temporary name, then rename)."""
    atomic_write(path, lambda f: f.write(json.dumps(obj, indent=2) + "\n"), binary=False)


def build_dataset(
    out_dir: str | os.PathLike,
    tasks: list[str],
    seeds: list[int],
    force: bool = False,
    on_episode: Callable[[str, int, Path, object], None] | None = None,
    progress=None,
) -> dict:
    """Record ``tasks x seeds`` episodes into ``out_dir`` and write its manifest.

    An episode file that already exists and matches the manifest is kept (so an
    interrupted build resumes); ``force`` records everything again.

    Returns:
        The manifest.
    """
    from gsc_replay.recorders.record import check_task_seed, record_to_file  # noqa: PLC0415

    from gsc_replay import __version__  # noqa: PLC0415
    from gsc_replay.provenance import git_revision, package_versions  # noqa: PLC0415
    from gsc_replay.logs.mcap_reader import episode_metadata, read_index  # noqa: PLC0415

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
            "command": f"gsc-replay dataset build --out {out} --tasks {','.join(tasks)} --seeds {_seed_spec(seeds)}",
        },
        "episodes": episodes,
    }
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


def _seed_spec(seeds: list[int]) -> str:
    if seeds and seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 1:
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(str(s) for s in seeds)


def load_manifest(directory: str | os.PathLike) -> dict:
    """Read a dataset's manifest.

    Raises:
        GscError: no manifest, or one that is not valid.
    """
    path = Path(directory) / MANIFEST
    if not path.exists():
        raise GscError(f"{directory} has no {MANIFEST}; is it a gsc-replay dataset directory?")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LogFormatError(f"{path} is not valid JSON (line {exc.lineno})") from None
    if manifest.get("manifest_version") != MANIFEST_VERSION or not isinstance(manifest.get("episodes"), list):
        raise LogFormatError(f"{path}: unknown manifest version {manifest.get('manifest_version')!r}")
    return manifest


def verify_dataset(directory: str | os.PathLike, manifest_dir: str | os.PathLike | None = None) -> list[dict]:
    """Check every file of a dataset against the sha256 in a manifest.

    Args:
        directory: the dataset's files.
        manifest_dir: where the manifest to check against lies (default:
            ``directory``); pointing it at the bundled dataset checks that a
            fresh recording reproduces it byte for byte.

    Returns:
        One ``{"file", "ok", "why"}`` per episode of the manifest.
    """
    directory = Path(directory)
    out = []
    for e in load_manifest(manifest_dir or directory)["episodes"]:
        path = directory / e["file"]
        if not path.exists():
            out.append({"file": e["file"], "ok": False, "why": "missing"})
        elif sha256_file(path) != e["sha256"]:
            out.append({"file": e["file"], "ok": False, "why": "sha256 differs from the manifest"})
        else:
            out.append({"file": e["file"], "ok": True, "why": ""})
    return out


def parse_seeds(spec: str) -> list[int]:
    """``"0-4"`` or ``"0,3,7"`` (or a mix) to a sorted list of distinct seeds.

    Raises:
        GscError: the spec is not of that form.
    """
    seeds: set[int] = set()
    try:
        for part in spec.split(","):
            part = part.strip()
            if "-" in part[1:]:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
    except ValueError:
        raise GscError(f"bad seed list {spec!r}; give seeds like 0-4 or 0,3,7 (whole numbers >= 0)") from None
    if any(s < 0 for s in seeds):
        raise GscError(f"bad seed list {spec!r}; seeds are whole numbers >= 0")
    return sorted(seeds)
