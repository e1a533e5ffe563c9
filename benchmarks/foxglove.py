"""Issue-15 speed targets, printed as JSON, each beside its reference measured in the same run.

    python -m benchmarks.foxglove [--repeats 3] [--log datasets/default/push_pull_seed0.mcap]

- ``mcap_out``: ``gsc-replay replay LOG --variant wired,wireless,fs --seeds 0`` with and without ``--mcap-out``
  (alternating, median of the repeats; whole processes, as a user runs them). Target: at most 1.5x.
- ``serve``: the speed factor ``serve`` achieves for Wired + Wireless + FS + periodic=4 (one channel seed, one
  Pinocchio thread) when asked for far more than the machine can do (no client, so no pacing and no network),
  against the 1x real time a viewer needs. Target: >= 1.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gsc_replay.policies.baselines import make_policy
from gsc_replay.replay import ReplayConfig
from gsc_replay.study.live import serve_replay

REPO = Path(__file__).resolve().parent.parent
EXE = Path(sys.executable).parent / "gsc-replay"


def _timed(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run([str(EXE), *args], check=True, capture_output=True)
    return time.perf_counter() - t


def mcap_overhead(log: Path, repeats: int) -> dict:
    base = ["replay", str(log), "--variant", "wired,wireless,fs", "--seeds", "0", "--threads", "1"]
    plain, with_mcap = [], []
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "replay.mcap"
        for _ in range(repeats):
            plain.append(_timed(base))
            with_mcap.append(_timed([*base, "--mcap-out", str(out), "--force"]))
        size = out.stat().st_size
    p, m = statistics.median(plain), statistics.median(with_mcap)
    return {"log": str(log), "replay_s": p, "replay_with_mcap_out_s": m, "ratio": m / p, "target_ratio": 1.5,
            "mcap_bytes": size, "repeats": repeats}


def serve_speed(log: Path) -> dict:
    warnings: list[str] = []
    names = ["wired", "wireless", "fs", "fs_periodic@4"]  # as `serve --policy periodic=4` names it
    stats = serve_replay(log, names, 0, ReplayConfig(threads=1), port=0, speed=1e6, warn=warnings.append,
                         wait_for_client=False, policies={"fs_periodic@4": make_policy("periodic", 4)})
    return {"log": str(log), "variants": names, "achieved_speed": stats["speed"],
            "target_speed": 1.0, "log_s": stats["log_s"], "wall_s": stats["wall_s"], "messages": stats["messages"]}


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--log", type=Path, default=REPO / "datasets" / "default" / "push_pull_seed0.mcap")
    a = ap.parse_args(argv)
    print(json.dumps({"mcap_out": mcap_overhead(a.log, a.repeats), "serve": serve_speed(a.log)}, indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
