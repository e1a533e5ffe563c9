"""The time ``gsc-replay --help`` takes, beside the interpreter's own start-up and the heavy imports it avoids.

    python -m benchmarks.cli_help [--repeats 9] [--json FILE]

Each measurement is a fresh process, alternately: ``python -c pass`` (the interpreter alone), ``python -m
gsc_replay --help`` and ``gsc-replay sweep --help`` (the CLI as a user runs it), and ``python -c "import
pinocchio, torch"`` (what ``--help`` does not load). Prints JSON: each one's median wall seconds over
``--repeats`` runs and the ratios to the interpreter alone, with the machine and revision.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import emit

COMMANDS = {
    "python": [sys.executable, "-c", "pass"],
    "help": [sys.executable, "-m", "gsc_replay", "--help"],
    "sweep_help": [sys.executable, "-m", "gsc_replay", "sweep", "--help"],
    "pinocchio_torch": [sys.executable, "-c", "import pinocchio, torch"],
}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    a = ap.parse_args(argv)
    times: dict[str, list[float]] = {k: [] for k in COMMANDS}
    for _ in range(a.repeats):
        for name, cmd in COMMANDS.items():
            t = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            times[name].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    emit("benchmarks.cli_help", argv, {"repeats": a.repeats, "median_wall_s": med,
                                       "ratio_to_python": {k: med[k] / med["python"] for k in med}, "runs_s": times},
         a.json)


if __name__ == "__main__":
    main()
