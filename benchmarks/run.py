"""Speed figures of gsc-replay, printed as JSON. Each figure stands beside its reference, measured in the same run.

    python -m benchmarks.run                 # everything
    python -m benchmarks.run --only read     # one group: record, read
    python -m benchmarks.run --repeats 5     # more repeats (medians are reported)

These machines are shared and noisy: compare the ratios and medians, not single timings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DATASET = REPO / "datasets" / "default"


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def bench_record(repeats: int) -> dict:
    """Recording speed: simulated seconds per wall second, MCAP writing included.

    Reference: real time (1.0); the goal is >= 10x on one core.
    """
    from gsc_replay.config import TASKS
    from gsc_replay.logs.writer import write_episode
    from recorders.record import record_episode

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for task in TASKS:
            sim, write, total, n = [], [], [], 0
            for k in range(repeats):
                t0 = time.perf_counter()
                ep, _ = record_episode(task, 0)
                t1 = time.perf_counter()
                write_episode(Path(tmp) / f"{task}{k}.mcap", ep, force=True)
                t2 = time.perf_counter()
                n = ep.n_slots
                sim.append(t1 - t0)
                write.append(t2 - t1)
                total.append(t2 - t0)
            sim_s = n / 1000.0
            out[task] = {
                "simulated_s": sim_s,
                "wall_s_median": statistics.median(total),
                "simulate_s_median": statistics.median(sim),
                "write_mcap_s_median": statistics.median(write),
                "x_real_time": sim_s / statistics.median(total),
                "goal_x_real_time": 10.0,
            }
    return out


def bench_read(repeats: int) -> dict:
    """Reading the JointState topic: our bulk reader against rosbags' AnyReader on the same file."""
    from rosbags.highlevel import AnyReader

    from gsc_replay.logs.mcap_reader import read_joint_states

    def ours(path):
        return read_joint_states(path)

    def rosbags(path):
        pos, vel, eff, stamps = [], [], [], []
        with AnyReader([path]) as r:
            conns = [c for c in r.connections if c.topic == "/joint_states"]
            for conn, _, raw in r.messages(connections=conns):
                m = r.deserialize(raw, conn.msgtype)
                stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
                pos.append(m.position)
                vel.append(m.velocity)
                eff.append(m.effort)
        return np.array(stamps), np.array(pos), np.array(vel), np.array(eff)

    out = {}
    files = sorted(DATASET.glob("*_seed0.mcap"))
    for path in files:
        t_ours, js = _median_time(lambda: ours(path), repeats * 3)
        t_ref, ref = _median_time(lambda: rosbags(path), repeats)
        n = len(js.stamp_ns)
        identical = (
            np.array_equal(js.stamp_ns, ref[0]) and np.array_equal(js.position, ref[1])
            and np.array_equal(js.velocity, ref[2]) and np.array_equal(js.effort, ref[3])
        )
        out[path.name] = {
            "messages": n,
            "ours_msgs_per_s": n / t_ours,
            "rosbags_anyreader_msgs_per_s": n / t_ref,
            "speedup": t_ref / t_ours,
            "identical_arrays": bool(identical),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["record", "read"], action="append")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args(argv)
    groups = args.only or ["record", "read"]
    from gsc_replay.provenance import git_revision, package_versions

    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "git_revision": git_revision(),
        "packages": package_versions(),
        "repeats": args.repeats,
    }
    if "record" in groups:
        result["record"] = bench_record(args.repeats)
    if "read" in groups:
        result["read_joint_states"] = bench_read(args.repeats)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
