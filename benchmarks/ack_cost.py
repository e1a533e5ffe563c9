"""What lost ACKs cost an ACK-timed periodic sender (PETC), paired over channel seeds, on a dataset's validation split.

    python -m benchmarks.ack_cost DATASET N_SEEDS [--k K] [--ack-loss P] [--split SPLIT] [--tasks T,...]
                                  [--episodes N] [--twin KEY=VALUE ...]

e.g. ``python -m benchmarks.ack_cost datasets/default 20`` (the default twin) and
``python -m benchmarks.ack_cost datasets/default 20 --twin kalman_jerk=3e3``.

Every episode of the split is replayed with Wireless and PETC (k slots) under channel seeds 0..N-1, once with every
ACK arriving and once with a share P of them lost. The data packets' channel realisation is the same in both runs
(the ACKs are drawn from a stream of their own, and Wireless is the same row in both), so the per-seed difference
of PETC's velocity-error increase is a paired one. Prints, per episode, the mean increase with ideal and with lossy
ACKs, their difference with its 95 % t-interval over the seeds and the packets sent; then the difference pooled
over the episodes with the cluster-robust interval (episodes as clusters,
:func:`~gsc_replay.sim.metrics.clustered_mean_ci95`).
Settings are chosen on the validation split, never on the test split.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gsc_replay.env import ReplayConfig
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies import baselines as B
from gsc_replay.replay import replay
from gsc_replay.sim.channel import ChannelConfig
from gsc_replay.sim.metrics import clustered_mean_ci95, mean_ci95
from gsc_replay.sim.twin import TwinConfig


def paired(path: Path, seeds: range, k: int, ack_loss: float, twin: TwinConfig) -> dict:
    """PETC's per-seed velocity-error increases (%) and mean packets sent, with ideal and with lossy ACKs."""
    log = load_trajectory(path)
    out = {}
    for loss in (0.0, ack_loss):
        # one thread: with lost ACKs the env steps a second twin batch (the sender's copy), and two batches
        # on two threads each run far slower than on one on a busy machine (the results are the same)
        cfg = ReplayConfig(channel=ChannelConfig(ack_loss=loss), twin=twin, threads=1)
        r = replay(log, ("wireless", "petc"), seeds, cfg, policies={"petc": B.make_policy("petc", k)})
        per = r["variants"]["petc"]["per_seed"]
        out[loss] = (np.array([p["velocity_error_increase_pct"] for p in per]),
                     float(np.mean([p["packets_sent"] for p in per])))
    return {"ideal": out[0.0][0], "lossy": out[ack_loss][0], "sent": (out[0.0][1], out[ack_loss][1])}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ack_cost", description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("n_seeds", type=int)
    ap.add_argument("--k", type=int, default=4, help="PETC's period (slots)")
    ap.add_argument("--ack-loss", type=float, default=0.1)
    ap.add_argument("--split", default="validation")
    ap.add_argument("--tasks", default="pick_place,pick_toss,push_pull")
    ap.add_argument("--episodes", type=int, default=0, help="first N episodes of the split per task (0: all)")
    ap.add_argument("--twin", nargs="*", default=[], metavar="KEY=VALUE", help="TwinConfig settings")
    a = ap.parse_args(argv)
    twin = TwinConfig(**{key: (v if key in ("estimator", "predictor") else float(v))
                         for key, v in (x.split("=", 1) for x in a.twin)})
    man = load_manifest(a.dataset)
    seeds = range(a.n_seeds)
    diffs: list[float] = []
    ideal: list[float] = []
    clusters: list[str] = []
    print(f"PETC k = {a.k}, ACK loss {a.ack_loss}, channel seeds 0-{a.n_seeds - 1}, split {a.split}, twin "
          f"{' '.join(a.twin) or 'default'}; velocity-error increase (%), ideal -> lossy ACKs")
    for task in a.tasks.split(","):
        eps = [e for e in man["episodes"] if e["task"] == task and e.get("split") == a.split]
        for e in eps[:a.episodes] if a.episodes else eps:
            r = paired(a.dataset / e["file"], seeds, a.k, a.ack_loss, twin)
            d = r["lossy"] - r["ideal"]
            ci = mean_ci95(d)
            print(f"{e['file']:24s} {r['ideal'].mean():.5f} -> {r['lossy'].mean():.5f}  difference "
                  f"{ci['mean']:+.5f} +- {ci['ci95']:.5f} ({100 * ci['mean'] / r['ideal'].mean():+.1f} %)  "
                  f"packets {r['sent'][0]:.0f} -> {r['sent'][1]:.0f}", flush=True)
            diffs += d.tolist()
            ideal += r["ideal"].tolist()
            clusters += [e["file"]] * len(d)
    pooled = clustered_mean_ci95(diffs, clusters)
    print(f"pooled difference {pooled['mean']:+.5f} +- {pooled['ci95']:.5f} points "
          f"({100 * pooled['mean'] / np.mean(ideal):+.1f} % of the ideal-ACK increase {np.mean(ideal):.5f}; "
          f"{pooled['n']} runs, {pooled.get('clusters', 1)} episodes)")


if __name__ == "__main__":
    main()
