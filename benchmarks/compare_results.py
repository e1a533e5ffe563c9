"""Compare two sweep run directories (their ``results.json``) or two JSON files, ignoring wall times and provenance.

    python -m benchmarks.compare_results RUN_A RUN_B      # prints every differing path; exit 0 iff identical

Used to show that a refactor changed no number: run the same sweep before and after, then compare.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

IGNORE = {"wall_s", "provenance", "train_wall_s", "eval_wall_s", "git_revision", "when"}


def differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Every path at which ``a`` and ``b`` differ (keys in IGNORE skipped; NaN equals NaN)."""
    out: list[str] = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in IGNORE:
                continue
            if k not in a or k not in b:
                out.append(f"{path}/{k}: only in {'B' if k not in a else 'A'}")
            else:
                out += differences(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):  # noqa: B905 - a length difference is reported above
            out += differences(x, y, f"{path}[{i}]")
    elif a != b and not (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
        out.append(f"{path}: {a!r} != {b!r}")
    return out


def main(argv: list[str]) -> int:
    a, b = (Path(x) for x in argv[:2])
    if a.is_dir():
        a, b = a / "results.json", b / "results.json"
    diff = differences(json.loads(a.read_text()), json.loads(b.read_text()))
    for line in diff[:60]:
        print(line)
    print(f"{len(diff)} differences" if diff else "identical (ignoring wall times and provenance)")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
