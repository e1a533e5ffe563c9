"""Why periodic's and PETC's error is not monotone in their period: the curves over k with the twin and the error
reference varied one at a time, on the validation split (decision record 0038 (docs/decisions/)).

    python -m benchmarks.baseline_curve [--ideal DIR] [--seeds N] [--kmax K] [--max-slots N] [--json FILE]
    python -m benchmarks.baseline_curve --only NAME,... --json FILE --append   # more configurations into FILE
    python -m benchmarks.baseline_curve --from reports/baseline-curve.json      # the table of a stored run

Replays every validation episode of the dataset's manifest (never the test split) with Wireless, periodic k and
PETC k for k = 1..K under the tuning's channel seeds (600 000 up; every (episode, seed) pair its own channel, as
the tuning has it), once per configuration:

- ``truth``: the defaults (errors against the log's truth topic, the Kalman twin);
- ``readings``: errors against the sensor readings (``--error-reference readings``);
- ``hold``: the twin's ``hold`` predictor (last delivered angle, zero velocity);
- ``fit_window_200ms``: ``TwinConfig.fit_window_s`` = 0.2 (the Kalman filter restarts only after a 200 ms gap,
  not after 50 ms);
- ``jerk_50``: ``TwinConfig.kalman_jerk`` = 50 (a Kalman filter that follows the angle noise less);
- ``ideal`` (with ``--ideal DIR``): the same validation episodes recorded with the ``ideal`` sensor profile
  (``gsc-replay dataset build --sensor-profile ideal --seeds 8-11 --out DIR``): no angle noise.

It also measures the twin's own noise gain: the mean |reference velocity| (rad/s) of a twin (default settings)
fed nothing but angle noise of the Kalman filter's assumed standard deviation, one delivery every k slots, on a
resting arm. Prints the Markdown table; ``--json`` keeps every figure, the command and the provenance (the
stored copy is ``reports/baseline-curve.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from gsc_replay.env import ReplayConfig
from gsc_replay.fsutil import atomic_write
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies import baselines as B
from gsc_replay.provenance import provenance
from gsc_replay.replay import replay_episodes
from gsc_replay.results import EPISODE_SEED_STRIDE
from gsc_replay.sim.twin import ObjectSpec, TwinBatch, TwinConfig
from gsc_replay.study.training import TUNE_SEED_BASE

DATASET = Path(__file__).resolve().parent.parent / "datasets" / "default"
FAMILIES = ("periodic", "petc")
CONFIGS: dict[str, tuple[str, dict]] = {
    "truth": ("auto", {}),
    "readings": ("readings", {}),
    "hold": ("auto", {"predictor": "hold"}),
    "fit_window_200ms": ("auto", {"fit_window_s": 0.2}),
    "jerk_50": ("auto", {"kalman_jerk": 50.0}),
}
"""Configuration name -> (error reference, TwinConfig settings) on the dataset's own validation episodes."""
METRICS = ("load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct", "mean_angle_error",
           "mean_velocity_error")


def validation_files(dataset: Path, ideal: Path | None = None) -> list[Path]:
    """The manifest's validation episodes (their copies in ``ideal`` when given); never a test episode."""
    man = load_manifest(dataset)
    names = [e["file"] for e in man["episodes"] if e.get("split") == "validation"]
    if not names:
        raise SystemExit(f"error: {dataset} has no validation episodes")
    if ideal is None:
        return [dataset / n for n in names]
    missing = [n for n in names if not (ideal / n).exists()]
    if missing:
        raise SystemExit(f"error: {ideal} lacks the validation episodes {', '.join(missing)}")
    return [ideal / n for n in names]


def curves(files: list[Path], ks: list[int], seeds: list[int], cfg: ReplayConfig, max_slots: int | None) -> dict:
    """Per family and k, the means over the runs (episodes x seeds) of :data:`METRICS`; and Wireless's errors."""
    trajs = [load_trajectory(f).head(max_slots) for f in files]
    names = {f"{fam}{k}": (fam, k) for fam in FAMILIES for k in ks}
    per_episode = [{n: B.make_policy(fam, k) for n, (fam, k) in names.items()} for _ in trajs]
    recs = replay_episodes(trajs, ("wireless", *names), [[s + i * EPISODE_SEED_STRIDE for s in seeds]
                                                          for i in range(len(trajs))], cfg, per_episode)
    out: dict = {"wireless": {m: float(np.mean([x[m] for r in recs for x in r["wireless"]]))
                              for m in ("mean_angle_error", "mean_velocity_error")}}
    for fam in FAMILIES:
        out[fam] = [{"k": k, **{m: float(np.mean([x[m] for r in recs for x in r[f"{fam}{k}"]])) for m in METRICS},
                     "max_velocity_error_increase_pct": float(max(x["velocity_error_increase_pct"]
                                                                  for r in recs for x in r[f"{fam}{k}"]))}
                    for k in ks]
    return out


def noise_gain(ks: list[int], twin: TwinConfig, slots: int = 20_000, seed: int = 0) -> list[float]:
    """Mean |reference velocity| (rad/s, over slots and joints) of a twin given only angle noise of standard
    deviation ``twin.kalman_sigma_q`` around a resting arm, one delivery every k slots (row by row)."""
    rng = np.random.default_rng(seed)
    q0 = np.zeros(7)
    tw = TwinBatch(len(ks), q0, q0, twin, ObjectSpec("none", np.zeros(3)), threads=1)
    period = np.array(ks)
    total = np.zeros(len(ks))
    counted = 0
    for t in range(slots):
        t_s = t * 1e-3
        rows = t % period == 0
        z = twin.kalman_sigma_q * rng.standard_normal((len(ks), 7))
        tw.receive(t_s, rows, z, np.zeros(len(ks), bool), False, np.zeros(len(ks), bool), 0.0)
        _, v_fb, _ = tw.reference_memo(t_s + 1e-3)  # the reference the next slot's step follows
        if t >= 1000:  # after the filter has settled
            total += np.abs(v_fb).mean(axis=0)
            counted += 1
    return [float(x) for x in total / counted]


def table(doc: dict) -> str:
    """The Markdown table and provenance line of a ``--json`` document."""
    c = doc["configs"]
    cols = [n for n in ("truth", "readings", "ideal", "hold", "fit_window_200ms", "jerk_50") if n in c]
    head = ["k", "periodic load red. (%)"] + [f"periodic Δv {n}" for n in cols] + \
        ["PETC load red. (%)", "PETC Δv truth", "PETC Δv jerk_50", "twin noise gain (rad/s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for i, k in enumerate(doc["ks"]):
        row = [str(k), f"{c['truth']['periodic'][i]['load_reduction_pct']:.1f}"]
        row += [f"{c[n]['periodic'][i]['velocity_error_increase_pct']:.4f}" for n in cols]
        row += [f"{c['truth']['petc'][i]['load_reduction_pct']:.1f}",
                f"{c['truth']['petc'][i]['velocity_error_increase_pct']:.4f}"]
        row += [f"{c['jerk_50']['petc'][i]['velocity_error_increase_pct']:.4f}" if "jerk_50" in c else "-",
                f"{doc['noise_gain'][i]:.4f}"]
        lines.append("| " + " | ".join(row) + " |")
    wl = "; ".join(f"{n} {c[n]['wireless']['mean_velocity_error']:.3g}" for n in cols)
    prov = doc["provenance"]
    lines += ["", f"*Δv: mean velocity-error increase over Wireless (percentage points; strict allows 0.005, "
                  f"relaxed 0.05), {doc['runs']} runs ({doc['episodes']} validation episodes x channel seeds "
                  f"{doc['seeds'][0]}-{doc['seeds'][-1]}); Wireless's mean velocity error: {wl}. "
                  f"`{doc['command']}`; revision {prov['git_revision'][:12]}, {prov['when']}.*"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.baseline_curve", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=DATASET)
    ap.add_argument("--ideal", type=Path, default=None, help="the validation episodes recorded with --sensor-profile "
                    "ideal")
    ap.add_argument("--seeds", type=int, default=2, help="channel seeds per episode (the tuning's, 600000 up)")
    ap.add_argument("--kmax", type=int, default=24)
    ap.add_argument("--max-slots", type=int, default=None)
    ap.add_argument("--only", default=None, help="comma-separated configurations (default: all)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures and provenance here")
    ap.add_argument("--append", action="store_true", help="add this run's configurations to the --json file's "
                    "(the same seeds and k; its command then lists both runs)")
    ap.add_argument("--from", dest="source", type=Path, default=None, help="print the table of this file")
    a = ap.parse_args(argv)
    if a.source is not None:
        print(table(json.loads(a.source.read_text())))
        return 0
    if a.seeds < 1 or a.kmax < 1:
        print("error: --seeds and --kmax must be >= 1", file=sys.stderr)
        return 2
    ks = list(range(1, a.kmax + 1))
    seeds = list(range(TUNE_SEED_BASE, TUNE_SEED_BASE + a.seeds))
    files = validation_files(a.dataset)
    base = ReplayConfig(threads=1)
    todo: dict[str, tuple[list[Path], ReplayConfig]] = {
        name: (files, replace(base, error_reference=ref, twin=TwinConfig(**tw))) for name, (ref, tw) in CONFIGS.items()}
    if a.ideal is not None:
        todo["ideal"] = (validation_files(a.dataset, a.ideal), base)
    if a.only:
        todo = {n: todo[n] for n in a.only.split(",")}
    configs = {}
    for name, (fs, cfg) in todo.items():
        print(f"{name}: {len(fs)} episodes x {len(seeds)} seeds", file=sys.stderr, flush=True)
        configs[name] = curves(fs, ks, seeds, cfg, a.max_slots)
    cmd = "python -m benchmarks.baseline_curve" + (f" --ideal {a.ideal}" if a.ideal else "") + \
        (f" --seeds {a.seeds}" if a.seeds != 2 else "") + (f" --kmax {a.kmax}" if a.kmax != 24 else "") + \
        (f" --max-slots {a.max_slots}" if a.max_slots else "") + (f" --only {a.only}" if a.only else "") + \
        (f" --json {a.json}" if a.json else "")
    doc = {"command": cmd, "ks": ks, "seeds": seeds, "episodes": len(files), "runs": len(files) * len(seeds),
           "validation_episodes": [f.name for f in files], "provenance": provenance(when=True),
           "noise_gain": noise_gain(ks, TwinConfig()), "configs": configs}
    if a.append and a.json is not None and a.json.exists():
        old = json.loads(a.json.read_text())
        if old["ks"] != ks or old["seeds"] != seeds or old["validation_episodes"] != doc["validation_episodes"]:
            print(f"error: {a.json} has other k, seeds or episodes", file=sys.stderr)
            return 2
        doc = {**old, "command": f"{old['command']} && {cmd} --append", "provenance": doc["provenance"],
               "configs": {**old["configs"], **configs}}
    print(table(doc))
    if a.json:
        text = json.dumps(doc, indent=1) + "\n"
        atomic_write(a.json, lambda f: f.write(text), binary=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
