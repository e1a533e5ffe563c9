"""Speed figures of gsc-replay, printed as JSON. Each figure stands beside its reference, measured in the same run.

    python -m benchmarks.run                 # everything
    python -m benchmarks.run --only read     # one group: record read replay scale policy baselines sweep gym build fuzz
    python -m benchmarks.run --only scale --minutes 60   # a one-hour log (about 10 minutes)
    python -m benchmarks.run --repeats 5     # more repeats (medians are reported)
    python -m benchmarks.run --only fuzz     # 10 000 fuzzed logs through inspect and replay's reader (~15 min)
    python -m benchmarks.run --only train    # one PPDQN policy's training on one core, beside the old loop's (~5 min)
    python -m benchmarks.run --only train --train-reference main --train-repeats 3   # against main, alternating
    python -m benchmarks.run --only record --record-reference main --repeats 10   # beside another revision's recorder
    python -m benchmarks.run --only numerics --repeats 5 --train-repeats 3  # portable against native numerics

These machines are shared and noisy: compare the ratios and medians, not single timings.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.revision import import_from, unpack

REPO = Path(__file__).resolve().parent.parent
DATASET = REPO / "datasets" / "default"


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def bench_record(repeats: int, reference: str | None = None) -> dict:
    """Recording speed: simulated seconds per wall second, MCAP writing included.

    Reference: real time (1.0); the goal is >= 10x on one core. ``reference``: a git revision whose recorder
    runs in the same run (:func:`bench_record_ab`) instead of real time.
    """
    if reference is not None:
        return bench_record_ab(repeats, reference)
    from gsc_replay.config import TASKS
    from gsc_replay.logs.writer import write_episode
    from gsc_replay.recorders.record import record_episode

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
                "reference_x_real_time": 1.0,
                "goal_x_real_time": 10.0,
            }
    return out


def _record_child(package_dir: str | None = None) -> None:
    """Record and write the episodes named on standard input (``task seed`` lines), one JSON line each: wall and
    CPU seconds of ``record_episode`` + ``write_episode``, the slots and the file's sha256. ``package_dir``:
    import ``gsc_replay`` and its recorders from there (a reference revision) instead."""
    if package_dir is not None:
        import_from(package_dir)
        import gsc_replay

        gsc_replay.__path__.append(package_dir)  # gsc_replay.recorders is the revision's recorders/ folder
    from gsc_replay.logs.writer import write_episode
    from gsc_replay.recorders.record import record_episode

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "episode.mcap"
        print(json.dumps({"ready": True}), flush=True)
        for line in sys.stdin:
            task, seed = line.split()
            t, c = time.perf_counter(), time.process_time()
            ep, _ = record_episode(task, int(seed))
            write_episode(out, ep, force=True)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            print(json.dumps({"wall_s": wall, "cpu_s": cpu, "n_slots": ep.n_slots,
                              "sha256": hashlib.sha256(out.read_bytes()).hexdigest()}), flush=True)


def _start_recorder(package_dir: str | None, env: dict[str, str] | None = None):
    """A :func:`_record_child` process (``package_dir``: the package of a reference revision), once it is ready."""
    import subprocess

    child = f"from benchmarks.run import _record_child; _record_child({package_dir!r})"
    proc = subprocess.Popen([sys.executable, "-c", child], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdin is not None and proc.stdout is not None
    json.loads(proc.stdout.readline())  # ready
    return proc


def _record_seed0(proc, task: str) -> dict:
    """Record seed 0 of ``task`` in a :func:`_start_recorder` process: its JSON line."""
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(f"{task} 0\n")
    proc.stdin.flush()
    return json.loads(proc.stdout.readline())


def bench_record_ab(repeats: int, reference: str) -> dict:
    """Recording speed of this checkout beside the recorder at git revision ``reference``, in the same run.

    Two processes, one per version (the reference's ``gsc_replay`` and ``recorders`` unpacked from git), record
    the same episode (seed 0 of each task) in turn, ``repeats`` times each after one unmeasured episode, the
    order alternating; the figures are medians, and the speed-ups the medians of the paired ratios. On a machine
    shared with other jobs the wall time also counts the waits for a core; the CPU time is the one-core cost.
    ``same_bytes``: every file of both versions had the same sha256.
    """

    from gsc_replay.config import TASKS

    start, record = _start_recorder, _record_seed0
    out: dict = {"reference_code": reference, "repeats": repeats, "goal_x_real_time": 10.0}
    with tempfile.TemporaryDirectory() as tmp:
        unpack(reference, tmp, "gsc_replay", "recorders")
        procs = {"this_checkout": start(None), "reference": start(tmp)}
        try:
            for task in TASKS:
                runs: dict[str, list[dict]] = {name: [] for name in procs}
                for proc in procs.values():
                    record(proc, task)  # imports, caches
                for k in range(repeats):
                    for name in (list(procs) if k % 2 == 0 else list(procs)[::-1]):
                        runs[name].append(record(procs[name], task))
                sim_s = runs["this_checkout"][0]["n_slots"] / 1000.0
                row: dict = {"simulated_s": sim_s}
                for name, rs in runs.items():
                    wall = statistics.median(r["wall_s"] for r in rs)
                    cpu = statistics.median(r["cpu_s"] for r in rs)
                    row[name] = {"wall_s_median": wall, "cpu_s_median": cpu, "x_real_time": sim_s / wall,
                                 "x_real_time_cpu": sim_s / cpu}
                pairs = list(zip(runs["reference"], runs["this_checkout"], strict=True))
                row["speedup_wall"] = statistics.median(a["wall_s"] / b["wall_s"] for a, b in pairs)
                row["speedup_cpu"] = statistics.median(a["cpu_s"] / b["cpu_s"] for a, b in pairs)
                row["same_bytes"] = len({r["sha256"] for rs in runs.values() for r in rs}) == 1
                out[task] = row
        finally:
            for proc in procs.values():
                assert proc.stdin is not None
                proc.stdin.close()
                proc.wait()
    return out


def _numerics_envs() -> dict[str, dict[str, str]]:
    """The environments of a process under the portable numerics' switches and of one under each library's own
    CPU dispatch (``GSC_REPLAY_NUMERICS=native``, none of the switches)."""
    from gsc_replay import numerics

    fresh = {k: v for k, v in os.environ.items()
             if k not in numerics.portable_env() and not k.startswith("GSC_REPLAY_NUMERICS")}
    threads = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return {"portable": {**fresh, **threads, **numerics.portable_env(fresh)},
            "native": {**fresh, **threads, "GSC_REPLAY_NUMERICS": "native"}}


def bench_numerics(repeats: int, train_repeats: int = 1, task: str = "pick_place", constraint: str = "strict") -> dict:
    """What portable numerics cost: recording (seed 0 of each task, ``repeats`` times) and one policy's training
    (``train_repeats`` times) in processes started under the portable switches and in processes with each
    library's own CPU dispatch, alternating, in the same run. Figures are medians; ``slowdown`` is the median of
    the paired ratios portable / native (1.10 = 10 % slower). ``portable_matches_manifest``: the portable
    recordings have the default dataset's sha256 (the native ones hold only on the CPU that made them)."""
    import subprocess

    from gsc_replay.config import TASKS
    from gsc_replay.logs.dataset import load_manifest

    envs = _numerics_envs()
    manifest = {e["file"]: e["sha256"] for e in load_manifest(DATASET)["episodes"]}
    out: dict = {"repeats": repeats, "train_repeats": train_repeats, "goal_slowdown_at_most": 1.10}

    record = _record_seed0
    procs = {name: _start_recorder(None, env) for name, env in envs.items()}
    try:
        for t in TASKS:
            runs: dict[str, list[dict]] = {name: [] for name in procs}
            for proc in procs.values():
                record(proc, t)  # imports, caches
            for k in range(repeats):
                for name in (list(procs) if k % 2 == 0 else list(procs)[::-1]):
                    runs[name].append(record(procs[name], t))
            row: dict = {name: {"cpu_s_median": statistics.median(r["cpu_s"] for r in rs),
                                "wall_s_median": statistics.median(r["wall_s"] for r in rs)}
                         for name, rs in runs.items()}
            pairs = list(zip(runs["portable"], runs["native"], strict=True))
            row["slowdown_cpu"] = statistics.median(a["cpu_s"] / b["cpu_s"] for a, b in pairs)
            row["slowdown_wall"] = statistics.median(a["wall_s"] / b["wall_s"] for a, b in pairs)
            row["portable_matches_manifest"] = all(r["sha256"] == manifest[f"{t}_seed0.mcap"] for r in runs["portable"])
            row["native_matches_manifest"] = all(r["sha256"] == manifest[f"{t}_seed0.mcap"] for r in runs["native"])
            out[f"record_{t}"] = row
    finally:
        for proc in procs.values():
            assert proc.stdin is not None
            proc.stdin.close()
            proc.wait()
    recs: dict[str, list[dict]] = {name: [] for name in envs}
    for k in range(max(1, train_repeats)):
        for name in (list(envs) if k % 2 == 0 else list(envs)[::-1]):
            child = f"from benchmarks.run import _train_child; _train_child({task!r}, {constraint!r}, {{}}, None)"
            res = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, cwd=REPO,
                                 env=envs[name], check=True)
            recs[name].append(json.loads(res.stdout.strip().splitlines()[-1]))
    train: dict = {"task": task, "constraint": constraint}
    for name, rs in recs.items():
        train[name] = {"wall_s_median": statistics.median(r["wall_s"] for r in rs),
                       "cpu_s_median": statistics.median(r["cpu_s"] for r in rs),
                       "cpu_s_runs": [r["cpu_s"] for r in rs], "weights_sha256": rs[0]["weights_sha256"]}
    pairs_t = list(zip(recs["portable"], recs["native"], strict=True))
    train["slowdown_cpu"] = statistics.median(a["cpu_s"] / b["cpu_s"] for a, b in pairs_t)
    train["slowdown_wall"] = statistics.median(a["wall_s"] / b["wall_s"] for a, b in pairs_t)
    out["train"] = train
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
        t_ours, js = _median_time(lambda path=path: ours(path), repeats * 3)
        t_ref, ref = _median_time(lambda path=path: rosbags(path), repeats)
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


def bench_replay(repeats: int, seeds: int = 100) -> dict:
    """Replay speed: twin-slots per second for Wired, Wireless and FS over many channel seeds.

    Reference, measured in the same run: Pinocchio's own ABA throughput, serial
    (``pin.aba``) and batched (``abaInParallel`` over as many twins as the replay
    steps). A twin-slot is one twin advanced by one 1 ms slot (Wired runs one
    twin for all seeds, since it has no channel).
    """
    import pinocchio as pin

    from gsc_replay import robot
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.replay import replay

    out = {}
    rows = 1 + 2 * seeds
    for path in sorted(DATASET.glob("*_seed0.mcap")):
        tr = load_trajectory(path)
        wall, _ = _median_time(lambda tr=tr: replay(tr, seeds=range(seeds)), repeats)
        out[path.name] = {
            "slots": tr.n_slots,
            "seeds": seeds,
            "twins": rows,
            "wall_s_median": wall,
            "twin_slots_per_s": rows * tr.n_slots / wall,
            "log_slots_x_seeds_per_s": tr.n_slots * seeds / wall,
            "goal_slots_per_s": 200_000,
        }
    m = robot.load_model(False)
    d = m.createData()
    rng = np.random.default_rng(0)
    q = np.array([pin.randomConfiguration(m) for _ in range(rows)]).T.copy()
    v = rng.normal(size=(7, rows))
    tau = rng.normal(size=(7, rows))
    a = np.zeros((7, rows))
    pool = pin.ModelPool(m, 2)
    n = 2000
    t_ser, _ = _median_time(lambda: [pin.aba(m, d, q[:, k % rows], v[:, k % rows], tau[:, k % rows])
                                     for k in range(n)], repeats)
    t_par, _ = _median_time(lambda: [pin.abaInParallel(2, pool, q, v, tau, a) for _ in range(n // 100)], repeats)
    out["pinocchio_aba_reference"] = {
        "serial_aba_per_s": n / t_ser,
        "abaInParallel_2_threads_aba_per_s": (n // 100) * rows / t_par,
        "note": "the replay calls RNEA and ABA once per twin-slot, plus its own bookkeeping",
    }
    return out


def bench_policy(repeats: int) -> dict:
    """PPDQN at deployment: one decision and a batch, next to the network's size and FLOPs; training steps/s.

    The paper reports 61 ns per decision on an RTX 3090 and counts 18 384 weights
    (15-128-128-1, no biases); our network has two outputs (Q of drop and send)
    and biases: 18 818 parameters.
    """
    import torch

    from gsc_replay.policies import ppdqn as P

    torch.set_num_threads(1)
    cfg = P.PPDQNConfig()
    dim = P.STATE_DIMS[cfg.state]
    net = P.make_network(cfg)
    n_params = sum(p.numel() for p in net.parameters())
    macs = dim * 128 + 128 * 128 + 128 * 2
    out = {"state_inputs": dim, "parameters": n_params, "flops_per_decision": 2 * macs, "paper_parameters": 18384,
           "paper_decision_ns_gpu": 61}
    for batch in (1, 1000):
        x = torch.randn(batch, dim)
        n = 2000 if batch == 1 else 200

        def run(n: int = n, x: torch.Tensor = x) -> None:
            with torch.no_grad():
                for _ in range(n):
                    net(x).argmax(1)

        t, _ = _median_time(run, repeats)
        out[f"decision_us_batch_{batch}"] = 1e6 * t / n
        out[f"decisions_per_s_batch_{batch}"] = n * batch / t
    pol = P.DQNPolicy(net)
    obs = np.random.default_rng(0).random((1, dim)).astype(np.float32)
    t, _ = _median_time(lambda: [pol.q_values(obs).argmax(axis=1) for _ in range(2000)], repeats)
    out["decision_us_batch_1_numpy_policy"] = 1e6 * t / 2000
    opt = torch.optim.RMSprop(net.parameters(), lr=1e-4)
    s, a, r, s2 = torch.randn(128, dim), torch.randint(0, 2, (128,)), torch.randn(128), torch.randn(128, dim)

    def steps():
        for _ in range(200):
            y = P.td_targets(r, s2, 0.9, net)
            q = net(s).gather(1, a[:, None]).squeeze(1)
            loss = torch.nn.functional.mse_loss(q, y)
            opt.zero_grad()
            loss.backward()
            opt.step()

    t, _ = _median_time(steps, repeats)
    out["gradient_steps_per_s_batch_128"] = 200 / t
    return out


def _hour_child(minutes: float, path: str) -> None:  # runs in a subprocess: peak memory of one replay
    import resource

    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.replay import replay

    t0 = time.perf_counter()
    tr = load_trajectory(path)
    t1 = time.perf_counter()
    replay(tr, variants=("wired", "wireless"), seeds=[0])
    t2 = time.perf_counter()
    print(json.dumps({"minutes": minutes, "slots": tr.n_slots, "load_s": t1 - t0, "replay_s": t2 - t1,
                      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def bench_scale(minutes_list) -> dict:
    """Long logs: time and peak memory of loading and replaying a joints-only 1 kHz log of each length.

    Each run is a fresh process (peak RSS is per process). The logs are
    written by mcap-ros2's writer as a robot's recorder would, in 1 s chunks.
    """
    import subprocess

    from tests.fixtures.robot_logs import smooth_motion

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for minutes in minutes_list:
            n = int(minutes * 60_000)
            path = Path(tmp) / f"long_{minutes}.mcap"
            _write_long_log(path, n, smooth_motion)
            child = f"from benchmarks.run import _hour_child; _hour_child({minutes}, {str(path)!r})"
            res = subprocess.run([sys.executable, "-c", child],
                                 capture_output=True, text=True, cwd=REPO, check=True)
            rec = json.loads(res.stdout.strip().splitlines()[-1])
            rec["file_mb"] = path.stat().st_size / 1e6
            rec["us_per_slot"] = 1e6 * (rec["load_s"] + rec["replay_s"]) / rec["slots"]
            out.append(rec)
    per = [r["us_per_slot"] for r in out]
    return {"runs": out, "us_per_slot_spread": max(per) / min(per),
            "extrapolated_hour_s": statistics.median(per) * 3.6e6 / 1e6, "peak_memory_goal_mb": 2048}


def _write_long_log(path: Path, n: int, motion) -> None:
    from mcap.writer import Writer

    from gsc_replay.logs import cdr
    from gsc_replay.logs.writer import ros2msg_definition

    names = [f"panda_joint{i}" for i in range(1, 8)]
    t0 = 1_600_000_000 * 10**9
    layout = cdr.encode_joint_state(0, "", names, np.zeros(7), np.zeros(7), np.zeros(7))
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "benchmark")
        sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg",
                                ros2msg_definition("sensor_msgs/msg/JointState"))
        cid = w.register_channel("/joint_states", "cdr", sid)
        for b0 in range(0, n, 60_000):
            k = np.arange(b0, min(n, b0 + 60_000))
            t = t0 + k * 1_000_000
            q = motion(k / 1000.0)
            dq = np.gradient(q, 1e-3, axis=0)
            rows = cdr.bulk_encode(layout, {**cdr.split_stamps(t), "position": q, "velocity": dq,
                                            "effort": np.zeros_like(q)})
            blob, width = rows.tobytes(), rows.shape[1]
            for i, ti in enumerate(t.tolist()):
                w.add_message(cid, ti, blob[i * width:(i + 1) * width], ti, int(k[i]))
                if (k[i] + 1) % 1000 == 0:
                    w.flush()
        w.finish()


TRAIN_REFERENCE_REVISION = "18b2a37"
"""The training benchmark's reference: the package at this revision (the loop before the per-slot overheads
were cut; the same numbers, same settings), unpacked from git into a temporary directory."""
SETTINGS_NEWER_THAN_REFERENCE = {"weight_average": 0.0}
"""PPDQNConfig fields that :data:`TRAIN_REFERENCE_REVISION` lacks, with the value that turns each off."""


def _train_child(task: str, constraint: str, overrides: dict, package_dir: str | None = None,
                 code: str = TRAIN_REFERENCE_REVISION) -> None:
    """Train one policy as ``gsc-replay train`` does (torch on one thread, the twins' dynamics on one thread)
    and print its wall and CPU time and the wall time of its parts as JSON. ``package_dir``: import
    ``gsc_replay`` from there instead (the reference revision ``code``) and say so.

    The parts are timed by wrappers around the functions that do them (a few microseconds a call, included
    in the wall): the env's step (twins, channel, FS), the DQN's decisions (Q values and exploration), the
    replay memory's adds, the gradient steps (sampling, forward passes, autograd, RMSProp; the loss and the
    tensor conversions fall under the bookkeeping; at the reference revision the online network's forward
    pass too) and the snapshot selection (its replays, with their env steps and decisions apart); the rest
    is the training loop's own bookkeeping."""
    if package_dir is not None:
        import_from(package_dir)
    import torch

    from gsc_replay import env as E
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.policies import ppdqn as P
    from gsc_replay.results import CONSTRAINTS
    from gsc_replay.study.training import TRAIN_SEED_BASE, split_episodes

    torch.set_num_threads(1)
    parts: dict[str, float] = {}
    where = ["train"]

    inside: list[str] = []  # the parts being timed (a call within a timed call of the same part is not timed again)

    def timed(owner, name: str, part: str, only: str | None = None) -> None:
        f = getattr(owner, name)

        def wrapper(*a, **k):
            if (only is not None and where[0] != only) or part in inside:
                return f(*a, **k)
            t = time.perf_counter()
            inside.append(part)
            try:
                return f(*a, **k)
            finally:
                inside.pop()
                key = f"{where[0]}:{part}"
                parts[key] = parts.get(key, 0.0) + time.perf_counter() - t
        setattr(owner, name, wrapper)

    timed(E.ReplayEnv, "step", "env_step")
    if hasattr(E.ReplayEnv, "_send"):  # the selection's episodes side by side: the env's step in its parts
        from gsc_replay.sim.twin import TwinBatch

        for owner, name in ((E.ReplayEnv, "_send"), (E.ReplayEnv, "_finish"), (TwinBatch, "receive"),
                            (TwinBatch, "step")):
            timed(owner, name, "env_step", only="select")
    timed(P.ReplayMemory, "add", "memory_add")
    timed(P.ReplayMemory, "sample", "gradient_steps")
    if hasattr(P, "RMSprop"):  # this checkout: decide() reads the view, then act()s
        timed(P.DQNPolicy, "act", "dqn_decide")
        for owner, name in ((P, "forward"), (torch.autograd, "grad"), (P.RMSprop, "step")):
            timed(owner, name, "gradient_steps")
        if hasattr(P, "td_gradients"):  # the loss's gradients written out (autograd.grad no longer called)
            timed(P, "td_gradients", "gradient_steps")
        if hasattr(P, "DQNBank"):  # the selection's snapshots decide together, not through act()
            timed(P.DQNBank, "_decide", "dqn_decide")
    else:  # the reference revision: the module call, backward() and torch's optimiser
        timed(P.DQNPolicy, "decide", "dqn_decide")
        for owner, name in ((P, "td_targets"), (torch.Tensor, "backward"), (torch.optim.RMSprop, "step")):
            timed(owner, name, "gradient_steps")
    select = P._select_snapshot

    def selection(*a, **k):
        where[0] = "select"
        t = time.perf_counter()
        try:
            return select(*a, **k)
        finally:
            parts["selection"] = time.perf_counter() - t
    P._select_snapshot = selection
    train_files, _ = split_episodes(DATASET, task)
    trajs = [load_trajectory(f) for f in train_files]
    cfg = P.PPDQNConfig(**overrides)
    t0, c0 = time.perf_counter(), time.process_time()
    res = P.train(trajs, CONSTRAINTS[constraint], cfg, E.ReplayConfig(threads=1),
                  channel_seeds=range(TRAIN_SEED_BASE, 10**9))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sel = parts.pop("selection", 0.0)
    train_parts = {k.split(":", 1)[1]: v for k, v in parts.items() if k.startswith("train:")}
    train_parts["loop_bookkeeping"] = wall - sel - sum(train_parts.values())
    # the selection's replays step the env and ask the snapshots too: those parts are reported apart
    sel_parts = {"total": sel, **{k.split(":", 1)[1]: v for k, v in parts.items() if k.startswith("select:")}}
    weights = b"".join(v.numpy().tobytes() for v in res.net.state_dict().values())
    print(json.dumps({"code": code if package_dir else "this checkout", "config": overrides,
                      "episodes_x_parallel": f"{cfg.episodes} x {cfg.parallel}", "select_last": cfg.select_last,
                      "select_seeds": cfg.select_seeds, "wall_s": wall, "cpu_s": cpu, "training_parts_s": train_parts,
                      "selection_parts_s": sel_parts, "gradient_steps": res.curves[-1]["gradient_steps"],
                      "training_slots": sum(trajs[e % len(trajs)].n_slots for e in range(cfg.episodes)),
                      "kept_episode": (res.selection or {}).get("kept_episode"),
                      "weights_sha256": hashlib.sha256(weights).hexdigest()}))


def bench_train(task: str = "pick_place", constraint: str = "strict", reference: bool = True,
                overrides: dict | None = None, reference_revision: str = TRAIN_REFERENCE_REVISION,
                repeats: int = 1, reference_defaults: bool = False) -> dict:
    """One PPDQN policy's training (the sweep's unit of work) on one core with this checkout (default settings,
    or ``overrides`` of :class:`~gsc_replay.policies.ppdqn.PPDQNConfig` fields), and the same training with the
    package at ``reference_revision`` (default :data:`TRAIN_REFERENCE_REVISION`) in the same run
    (``reference=False`` skips it; about 2.5 of the 4.5 minutes). The two kept networks' weights are compared
    (the cuts were to change no number). ``reference_defaults``: the reference trains with its own revision's
    default settings instead of this checkout's (the cost of a change of the defaults, such as the training
    budget; the weights then differ, and ``overrides`` apply to this checkout's run only). With ``repeats`` > 1
    the two alternate, ``repeats`` runs each, and the times are the medians (every run's are listed).

    Each run is a fresh single-threaded process (torch, Pinocchio and BLAS on one thread), on the default
    dataset's training split. On a machine shared with other jobs the wall time also counts the waits for a
    core; the CPU time (``cpu_s``) is the one-core cost. Goal: <= 60 s a policy (18 policies on 2 cores in
    15 min)."""
    import subprocess

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    overrides = dict(overrides or {})
    out: dict = {"task": task, "constraint": constraint, "goal_wall_s": 60}
    with tempfile.TemporaryDirectory() as tmp:
        runs: dict[str, str | None] = {"this_checkout": None}
        if reference and not reference_defaults:
            # the reference revision's defaults differ (cost_clip 10, ki 0.02, 20 episodes, target_margin 0.7,
            # select_last 8 at 18b2a37); both runs use this checkout's, so that the two kept networks compare
            # weight for weight
            from gsc_replay.policies.ppdqn import PPDQNConfig

            for name in ("cost_clip", "ki", "episodes", "target_margin", "select_last"):
                overrides.setdefault(name, getattr(PPDQNConfig(), name))
            # settings the reference revision does not have: off in this checkout's run, so that the weights
            # still compare (the averaging's lerp after each gradient step, about 0.7 s of a pick_place training,
            # is then not in its time)
            for name, off in SETTINGS_NEWER_THAN_REFERENCE.items():
                overrides.setdefault(name, off)
        settings = {"this_checkout": overrides, "reference": {} if reference_defaults else {
            k: v for k, v in overrides.items() if k not in SETTINGS_NEWER_THAN_REFERENCE}}
        if reference:
            unpack(reference_revision, tmp, "gsc_replay")
            runs["reference"] = tmp
        recs: dict[str, list[dict]] = {name: [] for name in runs}
        for _ in range(max(1, repeats)):
            for name, package_dir in runs.items():
                child = (f"from benchmarks.run import _train_child; _train_child({task!r}, {constraint!r}, "
                         f"{settings[name]!r}, {package_dir!r}, {reference_revision!r})")
                res = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, cwd=REPO,
                                     env=env, check=True)
                recs[name].append(json.loads(res.stdout.strip().splitlines()[-1]))
    for name, rs in recs.items():
        out[name] = {**rs[-1], "wall_s": statistics.median(r["wall_s"] for r in rs),
                     "cpu_s": statistics.median(r["cpu_s"] for r in rs)}
        if len(rs) > 1:
            out[name]["wall_s_runs"] = [r["wall_s"] for r in rs]
            out[name]["cpu_s_runs"] = [r["cpu_s"] for r in rs]
            out[name]["note"] = "wall_s and cpu_s: medians of the runs; the parts are the last run's"
    shas = {r["weights_sha256"] for rs in recs.values() for r in rs}
    if reference:
        out["speedup_wall"] = out["reference"]["wall_s"] / out["this_checkout"]["wall_s"]
        out["speedup_cpu"] = out["reference"]["cpu_s"] / out["this_checkout"]["cpu_s"]
        out["same_weights"] = len(shas) == 1
        if reference_defaults:
            out["reference"]["settings"] = "the reference revision's own defaults"
    else:
        out["reference"] = {"code": reference_revision, "note": "not measured in this run (--no-train-reference)"}
    return out


def bench_baselines(repeats: int, seeds: int = 20) -> dict:
    """Cost of each temporal policy in the replay: FS with the policy against FS with a send-all policy.

    The figure is the extra wall time per slot (for all its twins at once, and per twin) that a policy adds
    over a reference policy that decides nothing (same rows, same loop), measured in the same run.
    """
    from gsc_replay.env import SenderView, TemporalPolicy
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.policies.baselines import make_policy
    from gsc_replay.policies.ppdqn import DQNPolicy, PPDQNConfig, make_network
    from gsc_replay.replay import replay

    class SendAll(TemporalPolicy):
        """The reference: a policy that decides nothing (FS's message always goes), same rows and loop."""

        def reset(self, view: SenderView, rows: np.ndarray) -> None:
            pass

        def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
            return np.ones(len(rows), dtype=bool)

    tr = load_trajectory(DATASET / "pick_place_seed0.mcap")
    base, _ = _median_time(lambda: replay(tr, ("fs", "p"), range(seeds), policies={"p": SendAll()}), repeats)
    out = {"log": "pick_place_seed0.mcap", "seeds": seeds,
           "reference_send_all_us_per_twin_slot": 1e6 * base / (2 * seeds * tr.n_slots)}
    makers = {"periodic": lambda: make_policy("periodic", 4), "delta": lambda: make_policy("delta", 2e-3),
              "shadow": lambda: make_policy("shadow", 2.0), "weber": lambda: make_policy("weber", 0.1),
              "petc": lambda: make_policy("petc", 4), "ppdqn": lambda: DQNPolicy(make_network(PPDQNConfig()))}
    for name, mk in makers.items():
        wall, _ = _median_time(lambda mk=mk: replay(tr, ("fs", "p"), range(seeds), policies={"p": mk()}), repeats)
        out[name] = {"extra_us_per_slot": 1e6 * (wall - base) / tr.n_slots,
                     "extra_us_per_slot_per_twin": 1e6 * (wall - base) / (seeds * tr.n_slots),
                     "ratio_to_reference": wall / base}
    return out


def bench_sweep() -> dict:
    """The default sweep (3 tasks x strict, relaxed, all baselines, 20 evaluation seeds) in a fresh directory:
    wall time per stage and in all, and training steps per second (goal: <= 60 s a policy on one core, <= 15 min in
    all)."""
    from gsc_replay.results import CONSTRAINTS
    from gsc_replay.study.sweep import SweepConfig, run_sweep

    with tempfile.TemporaryDirectory() as d:
        cfg = SweepConfig(("pick_place", "pick_toss", "push_pull"), (CONSTRAINTS["strict"], CONSTRAINTS["relaxed"]),
                          DATASET)
        t0 = time.perf_counter()
        res = run_sweep(cfg, Path(d), log=lambda m: None)
        wall = time.perf_counter() - t0
    steps = {}
    for task, t in res["tasks"].items():
        for v, info in t.get("training", {}).items():
            n = info["curves"][-1]["gradient_steps"] if info["curves"] else 0
            steps[f"{task} {v}"] = {"wall_s": info["wall_s"], "gradient_steps": n,
                                    "gradient_steps_per_s": n / info["wall_s"]}
    return {"wall_s": wall, "goal_wall_s": 900, "stages_wall_s": res["wall_s"], "training": steps,
            "goal_train_wall_s": 60}


def bench_gym(repeats: int, rows: int = 64) -> dict:
    """The Gymnasium vector env (``gsc_replay/TemporalSelection-v0``, ``rows`` twins and their Wireless twins in
    one ReplayEnv) against the engine: ``replay()`` with an equivalent policy (the same periodic send mask),
    same log, same rows, measured in the same run. Figures: learning-row slots per second (slots x rows / s)."""
    from gsc_replay.env import SenderView
    from gsc_replay.gym import TemporalSelectionVectorEnv
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.replay import replay

    tr = load_trajectory(DATASET / "pick_place_seed0.mcap")
    n = tr.n_slots
    mask = (np.arange(n)[:, None] + np.arange(rows)[None, :]) % 3 == 0  # periodic, phase-shifted per row
    actions = mask.astype(np.int64)

    class Periodic:
        def reset(self, view: SenderView, rows: np.ndarray) -> None:
            pass

        def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
            return mask[view.t]

    def engine():
        return replay(tr, ("wireless", "p"), range(rows), policies={"p": Periodic()})

    def vector():
        venv = TemporalSelectionVectorEnv(tr, num_envs=rows)
        venv.reset(seed=0)
        total = np.zeros(rows)
        for t in range(n):
            _, _, _, _, info = venv.step(actions[t])
            total += info["bytes"]
        return total

    t_engine, ref = _median_time(engine, repeats)
    t_gym, load = _median_time(vector, repeats)
    same = bool(np.array_equal(load, [r["cumulative_load_bytes"] for r in ref["variants"]["p"]["per_seed"]]))
    return {"log": "pick_place_seed0.mcap", "slots": n, "rows": rows, "wireless_rows": rows,
            "vector_env_slots_x_rows_per_s": n * rows / t_gym, "engine_replay_slots_x_rows_per_s": n * rows / t_engine,
            "vector_env_wall_s_median": t_gym, "engine_wall_s_median": t_engine, "ratio_vector_env_to_engine":
            t_engine / t_gym, "same_loads": same}


def bench_build(repeats: int) -> dict:
    """Dataset build wall time (3 tasks x seed 0, files and manifest) with 1 and 2 worker processes,
    interleaved; the reference is the 1-worker build in the same run."""
    from gsc_replay.config import TASKS
    from gsc_replay.recorders.build import build_dataset

    times: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            for jobs in (1, 2):
                t = time.perf_counter()
                build_dataset(Path(tmp) / f"j{jobs}_{k}", list(TASKS), [0], jobs=jobs)
                times[jobs].append(time.perf_counter() - t)
    one, two = statistics.median(times[1]), statistics.median(times[2])
    return {"episodes": len(TASKS), "wall_s_median_1_worker": one, "wall_s_median_2_workers": two,
            "speedup_2_workers": one / two, "cpus": os.cpu_count()}


def bench_fuzz(cases: int, seed: int = 0, timeout_s: float = 20.0) -> dict:
    """The reader under fuzzing: ``cases`` record-aware mutants of three real logs (tests/fixtures/mcap_mutants),
    each through ``gsc-replay inspect`` (in-process) and replay's reader, counted as read, refused (the
    toolkit's one-line error), traceback (any other exception, or a CLI line that is not one ``error:``
    line) or hang (over ``timeout_s``); a mutant that is read is judged against its intact log
    (``mcap_mutants.judge``): read as the original, read changed where no CRC of the file shows the damage, or
    *silent* (read changed although a CRC shows it: a wrong answer). Peak RSS is this process's (run ``--only
    fuzz`` alone for it to be the fuzzing's). The goal: zero tracebacks, hangs and silent mutants, peak RSS under
    1.5 GB."""
    import resource
    from collections import Counter

    from tests.fixtures import mcap_mutants as M

    rng = M.RandomChooser(seed)
    by_kind: Counter = Counter()
    figures: Counter = Counter()
    examples: list[dict] = []
    slowest = (0.0, "")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        bases = {name: M.parse_layout(data) for name, data in M.base_logs(Path(tmp)).items()}
        path = Path(tmp) / "mutant.mcap"
        originals = {}
        for name, lay in bases.items():  # what each intact log reads as, for the mutants' verdicts
            path.write_bytes(lay.data)
            originals[name] = M.run_mutant(path, timeout_s)
        for _ in range(cases):
            base = rng.choice(sorted(bases))
            kind, mutant = M.mutate(bases[base], rng)
            path.write_bytes(mutant.data)
            t = time.perf_counter()
            try:
                outcome = M.run_mutant(path, timeout_s)
                verdict, changed = M.judge(bases[base], originals[base], mutant, outcome)
                # read with changed values although a CRC of the file shows the damage: a silent wrong answer
                how = {"refused": "refused", "same": "read", "undetectable": "read_changed_undetectable",
                       "silent": "silent"}[verdict]
                if verdict == "silent" and len(examples) < 20:
                    examples.append({"base": base, "mutation": mutant.what, "silent": changed})
            except M.Hang:
                how = "hangs"
            except Exception as exc:  # noqa: BLE001 - counting them is the point
                how = "tracebacks"
                if len(examples) < 20:
                    examples.append({"base": base, "mutation": mutant.what, "error": f"{type(exc).__name__}: {exc}"})
            dt = time.perf_counter() - t
            slowest = max(slowest, (dt, mutant.what))
            figures[how] += 1
            by_kind[f"{kind}:{how}"] += 1
    wall = time.perf_counter() - t0
    return {
        "cases": cases,
        "seed": seed,
        "read": figures["read"],
        "read_changed_undetectable": figures["read_changed_undetectable"],
        "silent": figures["silent"],
        "refused": figures["refused"],
        "tracebacks": figures["tracebacks"],
        "hangs": figures["hangs"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "goal_peak_rss_mb": 1500,
        "wall_s": wall,
        "mutants_per_s": cases / wall,
        "slowest_s": slowest[0],
        "slowest_mutation": slowest[1],
        "by_kind": dict(sorted(by_kind.items())),
        "traceback_examples": examples,
    }


def main(argv=None) -> int:
    from gsc_replay import numerics

    # measured as the gsc-replay command runs: under the portable numerics' switches (this process started again
    # under them when it was not), which every child process inherits; bench_numerics sets its own
    numerics.reexec_if_needed()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["record", "read", "replay", "scale", "policy", "baselines", "sweep", "gym",
                                       "build", "fuzz", "train", "numerics"], action="append")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=100, help="channel seeds for the replay benchmark")
    ap.add_argument("--minutes", default="1,2,4", help="log lengths for the scale benchmark (60 = one hour)")
    ap.add_argument("--fuzz-cases", type=int, default=10_000, help="mutants for the fuzz benchmark")
    ap.add_argument("--fuzz-seed", type=int, default=0, help="seed of the fuzz benchmark's mutations")
    ap.add_argument("--train-task", default="pick_place", help="task of the training benchmark")
    ap.add_argument("--train-constraint", default="strict", help="constraint of the training benchmark")
    ap.add_argument("--no-train-reference", action="store_true",
                    help="training benchmark: skip the run of the package at the reference revision")
    ap.add_argument("--train-reference", default=TRAIN_REFERENCE_REVISION, metavar="REV",
                    help=f"training benchmark: the git revision to compare with (default {TRAIN_REFERENCE_REVISION})")
    ap.add_argument("--train-repeats", type=int, default=1,
                    help="training benchmark: runs of each, alternating (medians are reported)")
    ap.add_argument("--train-reference-defaults", action="store_true",
                    help="training benchmark: the reference trains with its own revision's defaults (a change of "
                         "the defaults), not this checkout's settings")
    ap.add_argument("--train-config", default="{}",
                    help="training benchmark: JSON overrides of PPDQNConfig fields for this checkout's run")
    ap.add_argument("--record-reference", metavar="REV",
                    help="recording benchmark: run the recorder at this git revision beside this checkout's")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args(argv)
    groups = args.only or ["record", "read", "replay", "scale", "policy", "baselines", "gym"]
    from gsc_replay.provenance import git_revision, package_versions

    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "git_revision": git_revision(),
        "packages": package_versions(),
        "repeats": args.repeats,
    }
    if "record" in groups:
        result["record"] = bench_record(args.repeats, args.record_reference)
    if "read" in groups:
        result["read_joint_states"] = bench_read(args.repeats)
    if "replay" in groups:
        result["replay"] = bench_replay(args.repeats, args.seeds)
    if "policy" in groups:
        result["policy"] = bench_policy(args.repeats)
    if "baselines" in groups:
        result["baselines"] = bench_baselines(args.repeats)
    if "scale" in groups:
        result["scale"] = bench_scale([float(m) for m in args.minutes.split(",")])
    if "gym" in groups:
        result["gym"] = bench_gym(args.repeats)
    if "sweep" in groups:
        result["sweep"] = bench_sweep()
    if "build" in groups:
        result["build"] = bench_build(args.repeats)
    if "fuzz" in groups:
        result["fuzz"] = bench_fuzz(args.fuzz_cases, args.fuzz_seed)
    if "numerics" in groups:
        result["numerics"] = bench_numerics(args.repeats, args.train_repeats, args.train_task, args.train_constraint)
    if "train" in groups:
        result["train"] = bench_train(args.train_task, args.train_constraint, not args.no_train_reference,
                                      json.loads(args.train_config), args.train_reference, args.train_repeats,
                                      args.train_reference_defaults)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
