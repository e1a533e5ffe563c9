"""Datasets of recorded episodes: a directory of MCAP files and a ``manifest.json`` saying how each was made.

This module reads and checks datasets (manifests, sha256); it must not record. Building one records
episodes, which is the recorder's job: :mod:`gsc_replay.recorders.build` (an upper layer) writes manifests
through :func:`write_manifest` here, so ``logs/`` imports nothing above it.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from gsc_replay.errors import GscError, LogFormatError
from gsc_replay.fsutil import atomic_write
from gsc_replay.loaders import json_text, load_json, open_regular
from gsc_replay.logs.compare import compare_logs
from gsc_replay.seedset import parse_seed_set

MANIFEST = "manifest.json"
MANIFEST_VERSION = 1


def sha256_file(path: str | os.PathLike) -> str:
    """The sha256 of a regular file's bytes (hex).

    Raises:
        LogFormatError: the path is a FIFO, a device (``/dev/zero`` would be hashed forever), a socket or a
            directory, or cannot be opened.
    """
    h = hashlib.sha256()
    with open_regular(path, "episode", error=LogFormatError) as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def episode_filename(task: str, seed: int) -> str:
    """The file name of one recorded episode in a dataset directory."""
    return f"{task}_seed{seed}.mcap"


def write_json_atomic(path: Path, obj: object) -> None:
    """Write standard JSON atomically (temporary name, then rename; a NaN or an infinity as null)."""
    atomic_write(path, lambda f: f.write(json_text(obj) + "\n"), binary=False)


def load_manifest(directory: str | os.PathLike) -> dict:
    """Read the ``manifest.json`` of a dataset directory.

    Raises:
        GscError: no manifest, or one that is not valid.
    """
    path = Path(directory) / MANIFEST
    if not path.exists():
        raise GscError(f"{directory} has no {MANIFEST}; is it a gsc-replay dataset directory?")
    return read_manifest(path)


def read_manifest(path: str | os.PathLike) -> dict:
    """Read one manifest file (whatever its name).

    Raises:
        LogFormatError: the file is missing, a special file, or not a valid manifest (the guarded loader's
            limits: :func:`gsc_replay.loaders.load_json`).
    """
    path = Path(path)
    manifest = load_json(path, "manifest", error=LogFormatError)
    if (not isinstance(manifest, dict) or manifest.get("manifest_version") != MANIFEST_VERSION
            or not isinstance(manifest.get("episodes"), list)):
        version = manifest.get("manifest_version") if isinstance(manifest, dict) else None
        raise LogFormatError(f"{path}: unknown manifest version {version!r}")
    for k, e in enumerate(manifest["episodes"]):
        check_entry(e, f"{path}: episodes[{k}]")
    return manifest


_ENTRY_FIELDS: dict[str, tuple[type, ...]] = {"file": (str,), "sha256": (str,)}
_OPTIONAL_FIELDS: dict[str, tuple[type, ...]] = {"task": (str,), "seed": (int,), "success": (bool,),
                                                 "split": (str,), "bundled": (bool,),
                                                 "sensor_profile": (str,), "n_slots": (int,),
                                                 "bytes": (int,), "duration_s": (int, float)}


def check_entry(e: object, where: str) -> None:
    """One manifest entry: an object whose ``file`` is an ``.mcap`` name in the dataset directory (or in a
    sibling's, ``../OTHER/NAME.mcap``), with its sha256 (and the task and seed of its episode, where given,
    of the right types).

    Raises:
        LogFormatError: naming the entry and the field.
    """
    if not isinstance(e, dict):
        raise LogFormatError(f"{where} is {type(e).__name__}, not an object with (at least) file and sha256")
    for key, types in {**_ENTRY_FIELDS, **_OPTIONAL_FIELDS}.items():
        if key not in e:
            if key in _ENTRY_FIELDS:
                raise LogFormatError(f"{where} has no field {key!r}")
            continue
        v = e[key]
        if not isinstance(v, types) or (isinstance(v, bool) and bool not in types):
            raise LogFormatError(f"{where}: field {key!r} is {v!r}; expected {' or '.join(t.__name__ for t in types)}")
    name = e["file"]
    parts = Path(name).parts
    # a file of the dataset, or of a sibling dataset (datasets/bundled lists ../default/NAME.mcap): no more
    if (Path(name).is_absolute() or not name.endswith(".mcap") or "\\" in name
            or ".." in parts[1:] or (parts[:1] == ("..",) and len(parts) != 3)):
        raise LogFormatError(f"{where}: field 'file' is {name!r}; expected an .mcap file name in the dataset "
                             "directory (or ../SIBLING/NAME.mcap)")
    if e.get("seed", 0) < 0:
        raise LogFormatError(f"{where}: field 'seed' is {e['seed']}; expected a seed >= 0")


def write_manifest(directory: str | os.PathLike, manifest: dict) -> Path:
    """Write a dataset's ``manifest.json`` atomically; returns its path."""
    path = Path(directory) / MANIFEST
    write_json_atomic(path, manifest)
    return path


def verify_dataset(directory: str | os.PathLike, manifest: str | os.PathLike | None = None,
                   against: str | os.PathLike | None = None) -> list[dict]:
    """Check every file of a dataset against the sha256 in a manifest.

    Args:
        directory: the dataset's files.
        manifest: the manifest file to check against (default: ``directory``'s own ``manifest.json``);
            pointing it at the bundled dataset's checks that a fresh recording reproduces it byte for byte.
        against: a directory holding copies that match the manifest (default: the manifest's own directory);
            a differing file is compared with its copy there, when that copy matches the manifest, and the
            ``why`` names the first topic and message that differ, the largest difference and whether it looks
            like floating-point drift or damage (:func:`gsc_replay.logs.compare.compare_logs`).

    Returns:
        One ``{"file", "ok", "why"}`` per episode of the manifest.
    """
    directory = Path(directory)
    out = []
    manifest_path = directory / MANIFEST if manifest is None else Path(manifest)
    episodes = (load_manifest(directory) if manifest is None else read_manifest(manifest))["episodes"]
    reference_dir = Path(against) if against is not None else manifest_path.parent
    for e in episodes:
        path = directory / e["file"]
        if not path.exists():
            out.append({"file": e["file"], "ok": False, "why": "missing"})
            continue
        try:
            digest = sha256_file(path)
        except LogFormatError as exc:  # a FIFO or a device in place of an episode: that file fails, the rest go on
            out.append({"file": e["file"], "ok": False, "why": str(exc)})
            continue
        if digest != e["sha256"]:
            out.append({"file": e["file"], "ok": False, "why": _why_differs(path, reference_dir / e["file"], e)})
        else:
            out.append({"file": e["file"], "ok": True, "why": ""})
    return out


def _why_differs(path: Path, reference: Path, entry: dict) -> str:
    """Why ``path`` differs from its manifest entry, as far as a matching copy (``reference``) tells."""
    why = "sha256 differs from the manifest"
    try:
        same = reference.resolve() == path.resolve()
    except OSError:
        same = False
    if same or not reference.is_file() or sha256_file(reference) != entry["sha256"]:
        return f"{why} (no copy matching the manifest to compare with; give one with --against DIR)"
    return f"{why}: {compare_logs(reference, path).describe()}"


def write_bundled_manifest(source: str | os.PathLike, out_dir: str | os.PathLike) -> Path:
    """Write ``out_dir/manifest.json``: the entries of ``source``'s manifest marked ``"bundled": true``, each file
    named relative to ``out_dir``, so that ``out_dir`` is the bundled part of ``source`` (for quick runs and the
    test suite) without a copy of its files."""
    source, out_dir = Path(source), Path(out_dir)
    manifest = load_manifest(source)
    rel = Path(os.path.relpath(source, out_dir))
    episodes = [{**e, "file": (rel / e["file"]).as_posix()} for e in manifest["episodes"] if e.get("bundled")]
    if not episodes:
        raise GscError(f"{source / MANIFEST} marks no episode as bundled")
    seeds = sorted({int(e["seed"]) for e in episodes if "seed" in e})
    made_by = dict(manifest.get("made_by", {}))
    made_by["command"] = f"gsc-replay dataset bundle {source} --out {out_dir}"
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_manifest(out_dir, {
        "manifest_version": MANIFEST_VERSION,
        "description": f"The bundled part of {source.as_posix()} (seeds {', '.join(map(str, seeds))} of each task), "
                       "for quick runs and the test suite: every file is one of its files, named relative to here.",
        "made_by": made_by,
        "episodes": episodes,
    })


def parse_seeds(spec: str) -> list[int]:
    """``"0-4"`` or ``"0,3,7"`` (or a mix) to a sorted list of distinct seeds.

    The same sets as :func:`~gsc_replay.seedset.parse_seed_set`.

    Raises:
        GscError: the spec is not of that form.
    """
    return list(parse_seed_set(spec))
