"""Episodes side by side (one twin batch, :func:`gsc_replay.replay.replay_episodes`) against one by one, and
against another revision's side-by-side replay, on one split of the default dataset. Prints JSON.

    python -m benchmarks.episodes                                  # validation split, against 788ccc1
    python -m benchmarks.episodes --split test --seeds 10 --repeats 3 --reference main

Each run is a fresh single-threaded process (the twins' dynamics, BLAS and torch on one thread, as a sweep's
stage runs) that replays every episode of a task's split through Wired, Wireless, FS and five baseline
families (the tuning's and evaluation's kind of replay; ``shadow`` and ``petc`` read the twins' predicted
errors), ``--seeds`` channel seeds each: side by side with this checkout, one ``replay()`` per episode with
this checkout, and side by side with the package at ``--reference`` (unpacked from git). The three alternate,
``--repeats`` runs each; the figures are medians (every run's listed), and ``same_records`` says whether every
run of a task made the same per-seed records (a hash of them).

The reference's default, 788ccc1, is the revision before an ended episode's twins were dropped from the batch
and before the envs sharing a batch shared its reference.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from benchmarks.revision import REPO, import_from, unpack

DATASET = REPO / "datasets" / "default"
REFERENCE_REVISION = "788ccc1"
MODES = ("side_by_side", "one_by_one", "reference")


def _child(mode: str, task: str, split: str, seeds: int, package_dir: str | None) -> None:
    """Replay one task's split in this process (``mode``) and print wall, CPU and the records' hash."""
    if package_dir is not None:
        import_from(package_dir)
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.policies.baselines import make_policy
    from gsc_replay.replay import ReplayConfig, replay, replay_episodes

    manifest = json.loads((DATASET / "manifest.json").read_text())
    files = [DATASET / e["file"] for e in manifest["episodes"] if e["task"] == task and e["split"] == split]
    trajs = [load_trajectory(f) for f in files]
    variants = ("wired", "wireless", "fs", "periodic", "delta", "shadow", "weber", "petc")

    def pols() -> dict:
        return {"periodic": make_policy("periodic", 4), "delta": make_policy("delta", 2e-3),
                "shadow": make_policy("shadow", 2.0), "weber": make_policy("weber", 0.1),
                "petc": make_policy("petc", 4)}

    ss = [[s + 1000 * i for s in range(seeds)] for i in range(len(trajs))]
    cfg = ReplayConfig(threads=1)
    t0, c0 = time.perf_counter(), time.process_time()
    if mode == "one_by_one":
        recs = [{v: x["per_seed"] for v, x in replay(t, variants, s, cfg, policies=pols())["variants"].items()}
                for t, s in zip(trajs, ss, strict=True)]
    else:
        recs = replay_episodes(trajs, variants, ss, cfg, [pols() for _ in trajs])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    digest = hashlib.sha256(json.dumps(recs, sort_keys=True, default=repr).encode()).hexdigest()
    print(json.dumps({"wall_s": wall, "cpu_s": cpu, "records_sha256": digest,
                      "episode_slots": [t.n_slots for t in trajs]}))


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.episodes", description=__doc__.split("\n")[0])
    ap.add_argument("--split", default="validation", choices=["train", "validation", "test"])
    ap.add_argument("--tasks", default="pick_place,pick_toss,push_pull")
    ap.add_argument("--seeds", type=int, default=5, help="channel seeds per episode")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--reference", default=REFERENCE_REVISION, metavar="REV")
    ap.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        mode, task, split, seeds, pkg = args.child
        _child(mode, task, split, int(seeds), None if pkg == "-" else pkg)
        return
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out: dict = {"split": args.split, "seeds": args.seeds, "repeats": args.repeats, "reference": args.reference,
                 "tasks": {}}
    with tempfile.TemporaryDirectory() as tmp:
        unpack(args.reference, tmp, "gsc_replay")
        for task in args.tasks.split(","):
            runs: dict[str, list[dict]] = {m: [] for m in MODES}
            for _ in range(max(1, args.repeats)):
                for mode in MODES:
                    pkg = tmp if mode == "reference" else "-"
                    r = subprocess.run([sys.executable, "-m", "benchmarks.episodes", "--child",
                                        "side_by_side" if mode == "reference" else mode, task, args.split,
                                        str(args.seeds), pkg], cwd=REPO, env=env, capture_output=True, text=True,
                                       check=True)
                    runs[mode].append(json.loads(r.stdout.strip().splitlines()[-1]))
            med = {m: statistics.median(x["wall_s"] for x in runs[m]) for m in MODES}
            out["tasks"][task] = {
                "episode_slots": runs["side_by_side"][0]["episode_slots"],
                "wall_s_median": med, "wall_s_runs": {m: [x["wall_s"] for x in runs[m]] for m in MODES},
                "side_by_side_vs_one_by_one": med["one_by_one"] / med["side_by_side"],
                "side_by_side_vs_reference": med["reference"] / med["side_by_side"],
                "same_records": len({x["records_sha256"] for m in MODES for x in runs[m]}) == 1}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
