"""Compare two sweep run directories (their ``results.json``) or two JSON files, ignoring wall times and provenance.

    python -m benchmarks.compare_results RUN_A RUN_B      # prints every differing path; exit 0 iff identical

Used to show that a refactor changed no number: run the same sweep before and after, then compare
(:func:`gsc_replay.study.compare.differences`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gsc_replay.study.compare import differences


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
