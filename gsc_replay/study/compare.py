"""Compare two results stores (or any two JSON documents) number by number, ignoring what a re-run changes.

Pure: two parsed documents in, a list of differing paths out. ``benchmarks.compare_results`` is its command
line; ``tests/test_sweep_identity.py`` pins a small sweep with it.
"""

from __future__ import annotations

import math
from typing import Any

RERUN_KEYS = frozenset({"wall_s", "train_wall_s", "eval_wall_s", "provenance", "git_revision", "when"})
"""Keys whose values a re-run of the same computation changes: wall times, versions, revision, time."""


def differences(a: Any, b: Any, ignore: frozenset[str] = RERUN_KEYS, path: str = "") -> list[str]:
    """Every path at which ``a`` and ``b`` differ: a key in one only, a list length, a value or its type
    (1 and 1.0 differ; NaN equals NaN). Keys in ``ignore`` are skipped at any depth."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}/{k}: only in {'B' if k in b else 'A'}" for k in sorted((set(a) ^ set(b)) - ignore)]
        for k in a:
            if k in b and k not in ignore:
                out += differences(a[k], b[k], ignore, f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in differences(x, y, ignore, f"{path}[{i}]")]
    same = type(a) is type(b) and (a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)))
    return [] if same else [f"{path}: {a!r} != {b!r}"]
