"""The scale of the benchmark against the truth: the smoother reference's distance from the truth, the
Wired-to-Wireless gap, what FS's motion gate costs, and every preset's allowance on that scale.

    python -m benchmarks.truth_scale [--seeds N] [--json FILE] [--markdown FILE]

Reads the train and validation splits of ``datasets/default`` only (never the test split). For each task:

1. **Reference**: the readings and the smoothed readings (:func:`gsc_replay.sim.reference.smooth_readings`, for a
   few windows and orders) against the truth topic, on the train split, in the twin error's own units (mean over
   the 7 joints of ``|x - truth| / range``), beside the validation split's Wired-to-Wireless gap. The smoother is
   the reference of logs without truth; it is usable where its distance from the truth is small against the gaps
   being measured.
2. **Scale**: Wired, Wireless and FS against the truth on the validation split under channel seeds 0..N-1, with
   the default twin (``extrapolate``) and the ``hold`` predictor; FS with its motion gate v_th at 0.5, 1 (the
   default) and 2 mm/s and effectively off (v_th = 1e-9 m/s).
3. **Presets**: each preset's allowed increase as a multiple of the Wired-to-Wireless gap and of the Wireless error,
   and whether FS alone meets it (its mean increase over Wireless within the allowance).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from gsc_replay import numerics
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.provenance import provenance
from gsc_replay.recorders.build import complete_dataset
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.results import CONSTRAINTS
from gsc_replay.sim.features import FSConfig
from gsc_replay.sim.metrics import error_scales
from gsc_replay.sim.reference import SMOOTH_ORDER, SMOOTH_WINDOW_SLOTS, smooth_readings
from gsc_replay.sim.twin import TwinConfig

DATASET = Path("datasets/default")
TASKS = ("pick_place", "pick_toss", "push_pull")
SMOOTHERS = ((21, 2), (21, 3), (41, 2), (41, 3), (61, 3), (81, 3))
GATES_MM_S = (0.5, 1.0, 2.0, 1e-6)
"""FS motion-gate speeds measured (mm/s); 1e-6 mm/s is the gate effectively off."""


def _files(task: str, split: str) -> list[Path]:
    man = load_manifest(DATASET)
    return [DATASET / e["file"] for e in man["episodes"] if e["task"] == task and e.get("split") == split]


def _distance(x: np.ndarray, truth: np.ndarray, rng: np.ndarray) -> float:
    return float(np.mean(np.abs(x - truth) / rng))


def reference_rows(files: list[Path]) -> dict[str, dict[str, float]]:
    """Mean normalised distance from the truth of the readings and of each smoother, over ``files``."""
    q_rng, v_rng = error_scales()
    acc: dict[str, list[tuple[float, float]]] = {}
    for f in files:
        tr = load_trajectory(f)
        assert tr.q_true is not None and tr.dq_true is not None, f"{f} has no truth topic"
        acc.setdefault("readings", []).append((_distance(tr.q, tr.q_true, q_rng),
                                               _distance(tr.dq, tr.dq_true, v_rng)))
        for w, o in SMOOTHERS:
            q, dq = smooth_readings(tr.q, w, o)
            acc.setdefault(f"smoothed w{w} o{o}", []).append((_distance(q, tr.q_true, q_rng),
                                                              _distance(dq, tr.dq_true, v_rng)))
        # the floor of any smoother of the angles: the same smoother applied to the true angles themselves
        q, dq = smooth_readings(tr.q_true, SMOOTH_WINDOW_SLOTS, SMOOTH_ORDER)
        acc.setdefault("the default smoother of the TRUE angles", []).append((_distance(q, tr.q_true, q_rng),
                                                                             _distance(dq, tr.dq_true, v_rng)))
    return {k: {"angle": float(np.mean([a for a, _ in v])), "velocity": float(np.mean([b for _, b in v]))}
            for k, v in acc.items()}


def _fs_cfg(gate_mm_s: float) -> FSConfig:
    base = FSConfig()
    return replace(base, ee_precision_m=gate_mm_s * 1e-3 * base.precision_horizon_s)


def scale_rows(files: list[Path], seeds: int) -> dict[str, dict[str, float]]:
    """Per configuration, the mean errors and load reduction against the truth, over ``files`` x seeds."""
    trajs = [load_trajectory(f) for f in files]
    runs: dict[str, tuple[tuple[str, ...], ReplayConfig]] = {
        "extrapolate": (("wired", "wireless", "fs"), ReplayConfig()),
        "hold": (("wired", "wireless", "fs"), ReplayConfig(twin=replace(TwinConfig(), predictor="hold"))),
    }
    for g in GATES_MM_S:
        if g != 1.0:
            runs[f"fs gate {g:g} mm/s"] = (("wireless", "fs"), ReplayConfig(fs=_fs_cfg(g)))
    out: dict[str, dict[str, float]] = {}
    for name, (variants, cfg) in runs.items():
        acc: dict[str, dict[str, list[float]]] = {}
        for tr in trajs:
            r = replay(tr, variants, range(seeds), cfg)
            for v in variants:
                s = r["variants"][v]
                for m in ("mean_angle_error", "mean_velocity_error", "load_reduction_pct"):
                    acc.setdefault(v, {}).setdefault(m, []).append(s[m])
        for v, ms in acc.items():
            out[f"{name}: {v}"] = {m: float(np.mean(x)) for m, x in ms.items()}
    return out


def presets(scale: dict[str, dict[str, float]], predictor: str = "extrapolate") -> dict[str, dict[str, float]]:
    """Each preset's allowance over the gap and the Wireless error, and FS alone's increase over Wireless as a share
    of the allowance (<= 1: FS alone meets it on the mean)."""
    wired, wl, fs = (scale[f"{predictor}: {v}"] for v in ("wired", "wireless", "fs"))
    out = {}
    for name, c in CONSTRAINTS.items():
        row: dict[str, float] = {}
        for key, metric, pct in (("angle", "mean_angle_error", c.angle_pct), ("velocity", "mean_velocity_error",
                                                                               c.velocity_pct)):
            allow = pct / 100 * wl[metric] if c.relative else pct / 100
            gap = wl[metric] - wired[metric]
            row[f"{key}_x_gap"] = allow / gap if gap > 0 else float("nan")
            row[f"{key}_x_wireless"] = allow / wl[metric]
            row[f"fs_{key}_share_of_allowance"] = (fs[metric] - wl[metric]) / allow
        out[name] = row
    return out


def markdown(rows: dict) -> str:
    lines = ["### Reference: distance from the truth (train split), beside the validation Wired-to-Wireless gap", "",
             "| task | reference | angle | velocity | angle / gap | velocity / gap |",
             "| --- | --- | --- | --- | --- | --- |"]
    for task, r in rows.items():
        sc = r["scale"]
        gq = sc["extrapolate: wireless"]["mean_angle_error"] - sc["extrapolate: wired"]["mean_angle_error"]
        gv = sc["extrapolate: wireless"]["mean_velocity_error"] - sc["extrapolate: wired"]["mean_velocity_error"]
        for name, d in r["reference"].items():
            lines.append(f"| {task} | {name} | {d['angle']:.3g} | {d['velocity']:.3g} | {d['angle'] / gq:.3g} "
                         f"| {d['velocity'] / gv:.3g} |")
    lines += ["", "### Scale against the truth (validation split)", "",
              "| task | configuration | angle error | velocity error | load reduction (%) |",
              "| --- | --- | --- | --- | --- |"]
    for task, r in rows.items():
        for name, d in r["scale"].items():
            lines.append(f"| {task} | {name} | {d['mean_angle_error']:.4g} | {d['mean_velocity_error']:.4g} "
                         f"| {d['load_reduction_pct']:.1f} |")
    lines += ["", "### Presets on that scale (validation split, default twin)", "",
              "| task | preset | angle allowance / gap | velocity allowance / gap | angle allowance / Wireless "
              "| velocity allowance / Wireless | FS angle increase / allowance | FS velocity increase / allowance |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for task, r in rows.items():
        for name, d in r["presets"].items():
            lines.append(f"| {task} | {name} | {d['angle_x_gap']:.3g} | {d['velocity_x_gap']:.3g} "
                         f"| {d['angle_x_wireless']:.3g} | {d['velocity_x_wireless']:.3g} "
                         f"| {d['fs_angle_share_of_allowance']:.3g} | {d['fs_velocity_share_of_allowance']:.3g} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None)
    ap.add_argument("--reference-only", action="store_true", help="only part 1 (no replay: seconds)")
    args = ap.parse_args()
    numerics.reexec_if_needed()
    complete_dataset(DATASET)
    rows: dict[str, dict] = {}
    if args.reference_only:
        ref = {task: reference_rows(_files(task, "train")) for task in args.tasks.split(",")}
        lines = ["| task | reference | angle | velocity |", "| --- | --- | --- | --- |"]
        lines += [f"| {t} | {k} | {d['angle']:.3g} | {d['velocity']:.3g} |"
                  for t, r in ref.items() for k, d in r.items()]
        print("\n".join(lines))
        if args.json:
            args.json.write_text(json.dumps({"reference": ref, "split": "train", "provenance": provenance(when=True),
                                             "command": f"python -m benchmarks.truth_scale --reference-only "
                                                        f"--tasks {args.tasks}"}, indent=2) + "\n")
        return
    for task in args.tasks.split(","):
        scale = scale_rows(_files(task, "validation"), args.seeds)
        rows[task] = {"reference": reference_rows(_files(task, "train")), "scale": scale,
                      "presets": {p: presets(scale, p) for p in ("extrapolate", "hold")}["extrapolate"],
                      "presets_hold": presets(scale, "hold")}
        print(f"{task} done", flush=True)
        if args.json:  # after every task, so that a long run keeps what it measured
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"figures": rows, "partial": True}, indent=2) + "\n")
    text = markdown(rows)
    print(text)
    out = {"figures": rows, "seeds": args.seeds, "splits": {"reference": "train", "scale": "validation"},
           "provenance": provenance(when=True),
           "command": f"python -m benchmarks.truth_scale --seeds {args.seeds} --tasks {args.tasks}"}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    if args.markdown:
        args.markdown.write_text(text)


if __name__ == "__main__":
    main()
