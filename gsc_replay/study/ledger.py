"""The test ledger: every run that reads a dataset's test split, in order, as a hash chain.

A final run (``gsc-replay sweep --final``) appends a ``read`` entry *before* its first test stage (the
revision, command, date, dataset, test episodes and the cells it evaluates) and a ``result`` entry once its
store is written (the sha256 of its ``results.json``). Each entry holds the sha256 of the one before it and its
own, so an entry edited or removed by hand breaks the chain, and :func:`check_ledger` names the first entry
that no longer matches. A store's figures are a final run's when its ``results.json`` hashes to a ``result``
entry's ``results_sha256`` (:func:`entry_of_store`); the README's tables name that entry.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write, check_output_target
from gsc_replay.loaders import load_json
from gsc_replay.logs.dataset import sha256_file

LEDGER_VERSION = 1
DEFAULT_LEDGER = Path("reports/test-ledger.json")
"""Where the project's ledger lives, beside the stores it lists."""
GENESIS = "0" * 64
"""The ``prev_sha256`` of the first entry."""


class LedgerError(GscError):
    """A ledger that is missing, not a ledger, or whose chain no longer matches its entries."""


def _digest(entry: Mapping[str, Any]) -> str:
    body = {k: v for k, v in entry.items() if k != "entry_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def init_ledger(path: Path) -> None:
    """Write an empty ledger at ``path``.

    Raises:
        LedgerError: ``path`` exists already (a ledger is never started again over an old one).
    """
    path = Path(path)
    if path.exists():
        raise LedgerError(f"{path} exists already; a ledger is started once and only appended to")
    check_output_target(path)
    _write(path, [])


def _write(path: Path, entries: Sequence[Mapping[str, Any]]) -> None:
    text = json.dumps({"ledger_version": LEDGER_VERSION, "entries": list(entries)}, indent=2) + "\n"
    atomic_write(path, lambda f: f.write(text), binary=False)


def check_ledger(path: Path) -> list[dict[str, Any]]:
    """The entries of the ledger at ``path``, after checking its chain.

    Raises:
        LedgerError: the file is missing (with how to start one), is not a ledger, or an entry's hash or link
            no longer matches (it was edited, removed or reordered by hand).
    """
    path = Path(path)
    if not path.exists():
        raise LedgerError(f"test ledger {path} does not exist: a final run records its test read there; start one "
                          f"with 'gsc-replay ledger init {path}' (or give --ledger)")
    d = load_json(path, "test ledger")
    if not isinstance(d, dict) or d.get("ledger_version") != LEDGER_VERSION or not isinstance(d.get("entries"), list):
        raise LedgerError(f"{path} is not a test ledger (version {LEDGER_VERSION} with a list of entries)")
    prev = GENESIS
    out = []
    for i, e in enumerate(d["entries"]):
        if not isinstance(e, dict) or e.get("n") != i:
            raise LedgerError(f"test ledger {path}: entry {i} is not entry number {i}; entries were removed or "
                              "reordered by hand (restore the file from version control)")
        if e.get("prev_sha256") != prev or e.get("entry_sha256") != _digest(e):
            raise LedgerError(f"test ledger {path}: entry {i} no longer matches its hash; it was edited by hand "
                              "(restore the file from version control)")
        prev = e["entry_sha256"]
        out.append(e)
    return out


def append_entry(path: Path, fields: Mapping[str, Any]) -> dict[str, Any]:
    """Append an entry (``fields`` and the chain's own: ``n``, ``date``, ``prev_sha256``, ``entry_sha256``)
    to a checked ledger; returns it.

    Raises:
        LedgerError: as :func:`check_ledger`.
    """
    entries = check_ledger(path)
    e: dict[str, Any] = {"n": len(entries), "date": datetime.now(UTC).isoformat(timespec="seconds"),
                         **fields, "prev_sha256": entries[-1]["entry_sha256"] if entries else GENESIS}
    e["entry_sha256"] = _digest(e)
    _write(path, [*entries, e])
    return e


def record_read(path: Path, *, revision: str | None, command: str | None, dataset: str, out: str,
                cells: Sequence[str], episodes: Sequence[str]) -> dict[str, Any]:
    """The ``read`` entry of a final run, appended before it reads the test split."""
    return append_entry(path, {"kind": "read", "revision": revision, "command": command, "dataset": dataset,
                               "out": out, "cells": list(cells), "test_episodes": list(episodes)})


def record_result(path: Path, read: Mapping[str, Any], results: Path) -> dict[str, Any]:
    """The ``result`` entry of the final run whose ``read`` entry is ``read``: its store's sha256."""
    return append_entry(path, {"kind": "result", "of": read["n"], "out": read["out"],
                               "results_sha256": sha256_file(results)})


def entry_of_store(entries: Sequence[Mapping[str, Any]], results: Path) -> Mapping[str, Any] | None:
    """The ``result`` entry whose ``results_sha256`` is that of ``results`` (None: not a final run's store,
    or one changed since)."""
    h = sha256_file(results)
    return next((e for e in entries if e.get("kind") == "result" and e.get("results_sha256") == h), None)


def reads(entries: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The ``read`` entries: every test read the ledger records."""
    return [e for e in entries if e.get("kind") == "read"]


__all__ = ["DEFAULT_LEDGER", "LedgerError", "append_entry", "check_ledger", "entry_of_store", "init_ledger",
           "reads", "record_read", "record_result"]
