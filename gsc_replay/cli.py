"""The ``gsc-replay`` command: thin click wiring over one library call per command.

Each command turns flags into arguments, calls the library, prints, and turns
the library's own exceptions into a one-line ``error: ...`` and exit status 1.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from pathlib import Path

import click

from gsc_replay import __version__
from gsc_replay.config import TASKS
from gsc_replay.errors import GscError

DEFAULT_RECORD_DIR = Path("datasets/recorded")
DEFAULT_DATASET = Path("datasets/default")


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(1)


def handle_errors(fn):
    """Report the toolkit's errors (and a missing optional dependency) in one line, exit 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except GscError as exc:
            _fail(str(exc))
        except ModuleNotFoundError as exc:
            if exc.name == "pybullet":
                _fail("recording needs PyBullet: pip install 'gsc-replay[sim]'")
            raise
        except KeyboardInterrupt:
            _fail("interrupted; nothing was written under the output name")

    return wrapper


class _Progress:
    """A progress bar on a terminal, nothing otherwise."""

    def __init__(self, label: str):
        self.label = label
        self.bar = None
        self.done = 0

    def __call__(self, done: int, total: int) -> None:
        if not sys.stderr.isatty():
            return
        if self.bar is None:
            self.bar = click.progressbar(length=total, label=self.label, file=sys.stderr)
            self.bar.__enter__()
        self.bar.update(done - self.done)
        self.done = done
        if done >= total:
            self.bar.__exit__(None, None, None)
            self.bar, self.done = None, 0


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gsc-replay")
def main() -> None:
    """Record, replay and compare goal-oriented semantic communication for robot-arm digital twins."""


@main.command()
@click.option("--task", required=True, type=click.Choice(list(TASKS)), help="Task to perform.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed: object start and sensor noise.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Output .mcap file [default: datasets/recorded/TASK_seedSEED.mcap].")
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@handle_errors
def record(task: str, seed: int, out: Path | None, force: bool) -> None:
    """Record one 1 kHz episode of TASK with the PyBullet physical twin to an MCAP file."""
    from gsc_replay.recorders.record import record_to_file  # noqa: PLC0415

    from gsc_replay.logs.dataset import episode_filename  # noqa: PLC0415

    out = out or DEFAULT_RECORD_DIR / episode_filename(task, seed)
    path, outcome, n = record_to_file(task, seed, out, force=force, progress=_Progress(f"{task} seed {seed}"))
    detail = ", ".join(f"{k} {v:.3f}" for k, v in outcome.detail.items())
    click.echo(f"wrote {path} ({n} slots, {n / 1000:.3f} s, {path.stat().st_size / 1e6:.2f} MB); "
               f"task {'succeeded' if outcome.success else 'FAILED'}: {detail}")
    if not outcome.success:
        sys.exit(3)


@main.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--joint-topic", default=None, help="JointState topic to use [default: the first one].")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def inspect(log: Path, joint_topic: str | None, as_json: bool) -> None:
    """Summarise LOG: topics, counts, rate, duration, gaps, phases."""
    from gsc_replay.logs.inspect import inspect_log  # noqa: PLC0415

    summary = inspect_log(log, joint_topic=joint_topic)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(render_inspect(summary))
    if not summary["complete"]:
        sys.exit(2)


def render_inspect(s: dict) -> str:
    """The text form of an inspect summary."""
    lines = [f"{s['file']}  ({s['size_bytes'] / 1e6:.2f} MB, {s['messages']} messages, {s['duration_s']:.3f} s)"]
    if not s["complete"]:
        lines.append(f"  WARNING: {s['error']}")
        lines.append(f"  readable: {s['messages']} messages from {s['start_ns']} to {s['end_ns']} ns")
    ep = s.get("episode") or {}
    if ep:
        lines.append(f"  episode: task {ep.get('task')}, seed {ep.get('seed')}, success {ep.get('success')}"
                     f" ({ep.get('success_detail', '')}), format v{ep.get('format_version')}")
    lines.append(f"  {'topic':26s} {'type':34s} {'count':>7s} {'rate Hz':>9s} {'step ms':>8s} {'max ms':>8s} {'gaps':>5s}")
    for name, t in s["topics"].items():
        rate = f"{t['rate_hz']:.1f}" if t.get("rate_hz") else "-"
        step = f"{t['median_step_ms']:.3f}" if "median_step_ms" in t else "-"
        mx = f"{t['max_step_ms']:.3f}" if "max_step_ms" in t else "-"
        gaps = str(t.get("gaps", "-"))
        lines.append(f"  {name:26s} {t['type']:34s} {t['count']:7d} {rate:>9s} {step:>8s} {mx:>8s} {gaps:>5s}")
    if s["joint_names"]:
        lines.append(f"  joints ({s['joint_topic']}): {', '.join(s['joint_names'])}")
    if s["phases"]:
        lines.append("  phases:")
        for ph in s["phases"]:
            lines.append(f"    {ph['start_s']:7.3f}-{ph['end_s']:7.3f} s  {ph['phase']:12s} {ph['messages']:6d} slots")
    return "\n".join(lines)


def _channel_options(fn):
    from gsc_replay.sim.channel import ChannelConfig  # noqa: PLC0415

    d = ChannelConfig()
    opts = [
        click.option("--nakagami-m", type=float, default=d.nakagami_m, show_default=True, help="Nakagami shape m."),
        click.option("--omega", type=float, default=d.omega, show_default=True, help="Nakagami scale Omega."),
        click.option("--path-loss-exp", type=float, default=d.path_loss_exp, show_default=True, help="Path-loss exponent alpha."),
        click.option("--distance-m", type=float, default=d.distance_m, show_default=True, help="Distance d (m)."),
        click.option("--tx-power-dbm", type=float, default=d.tx_power_dbm, show_default=True, help="Transmit power P (dBm)."),
        click.option("--noise-dbm", type=float, default=d.noise_dbm, show_default=True, help="Noise power (dBm)."),
        click.option("--snr-threshold-db", type=float, default=d.snr_threshold_db, show_default=True, help="Decoding threshold beta (dB)."),
        click.option("--channel-model", "model", type=click.Choice(["nakagami", "gilbert_elliott", "jakes"]),
                     default=d.model, show_default=True,
                     help="Independent Nakagami-m fading (the paper), bursty Gilbert-Elliott losses, or Jakes-correlated Rayleigh fading."),
        click.option("--ge-loss", type=float, default=d.ge_loss, show_default=True, help="Gilbert-Elliott mean loss rate, in (0, 1)."),
        click.option("--ge-burst", type=float, default=d.ge_burst, show_default=True, help="Gilbert-Elliott mean burst length (slots, >= 1)."),
        click.option("--speed-mps", type=float, default=d.speed_mps, show_default=True, help="Speed for the Jakes Doppler frequency (m/s)."),
        click.option("--carrier-ghz", type=float, default=d.carrier_ghz, show_default=True, help="Carrier frequency for the Jakes model (GHz)."),
        click.option("--ack-loss", type=float, default=d.ack_loss, show_default=True, help="Probability that an ACK is lost on the downlink, in [0, 1)."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def _twin_options(fn):
    opts = [
        click.option("--mass-error", type=float, default=0.0, show_default=True,
                     help="Twin model mismatch: scale link masses and inertias of the twin's plant by 1 + this."),
        click.option("--viscous-friction", type=float, default=0.0, show_default=True,
                     help="Twin model mismatch: viscous joint friction in the twin's plant (N m s/rad)."),
        click.option("--coulomb-friction", type=float, default=0.0, show_default=True,
                     help="Twin model mismatch: Coulomb joint friction in the twin's plant (N m)."),
        click.option("--fit-window-s", type=float, default=0.05, show_default=True,
                     help="Twin: deliveries older than this (s) are not used for its velocity and acceleration estimate."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


TWIN_KEYS = ("mass_error", "viscous_friction", "coulomb_friction", "fit_window_s")
"""Twin settings every replaying command takes (the model mismatch and the estimate's window)."""

CHANNEL_KEYS = ("nakagami_m", "omega", "path_loss_exp", "distance_m", "tx_power_dbm", "noise_dbm", "snr_threshold_db",
                "model", "ge_loss", "ge_burst", "speed_mps", "carrier_ghz", "ack_loss")


@main.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--variant", "variants", default=None,
              help="Comma-separated: wired, wireless, fs [default: all the log's topics allow].")
@click.option("--seeds", "n_seeds", type=click.IntRange(min=1), default=20, show_default=True,
              help="Number of channel realisations.")
@click.option("--seed-base", type=click.IntRange(min=0), default=0, show_default=True,
              help="First channel seed (seeds are seed-base .. seed-base + seeds - 1).")
@click.option("--joint-topic", default=None, help="JointState topic [default: /joint_states or the only one].")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the results as JSON here.")
@click.option("--trace-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the per-slot trace (Parquet) here.")
@_channel_options
@_twin_options
@click.option("--predictor", type=click.Choice(["extrapolate", "hold"]), default="extrapolate", show_default=True,
              help="How the twin carries the last delivered angles forward.")
@click.option("--omega-n", type=float, default=None, help="Twin tracking-loop natural frequency (rad/s) [default: 150].")
@click.option("--threads", type=click.IntRange(min=1), default=2, show_default=True, help="Threads for the twin's dynamics.")
@click.option("--policy", "policy_specs", multiple=True, metavar="FAMILY=VALUE",
              help="Also replay a non-learning policy on top of FS: periodic=K, delta=RAD, weber=K, shadow=THETA, petc=K "
                   "(repeatable).")
@click.option("--header-bytes", type=click.IntRange(0, 65535), default=0, show_default=True,
              help="Per-packet overhead added to every transmission (0: the paper's payload-only accounting).")
@click.option("--force", is_flag=True, help="Overwrite existing --json / --trace-out files.")
@handle_errors
def replay(log: Path, variants: str | None, n_seeds: int, seed_base: int, joint_topic: str | None,
           json_out: Path | None, trace_out: Path | None, predictor: str, omega_n: float | None, threads: int,
           policy_specs: tuple[str, ...], header_bytes: int, force: bool, **channel) -> None:
    """Replay LOG through the Wired, Wireless and FS baselines into the Pinocchio digital twin."""
    from gsc_replay.sim.channel import ChannelConfig  # noqa: PLC0415
    from gsc_replay.replay import VARIANTS, ReplayConfig  # noqa: PLC0415
    from gsc_replay.study.replay_io import run_replay_command  # noqa: PLC0415
    from gsc_replay.sim.twin import TwinConfig  # noqa: PLC0415

    chosen = None
    if variants is not None:
        chosen = [v.strip() for v in variants.split(",") if v.strip()]
        bad = [v for v in chosen if v not in VARIANTS]
        if bad or not chosen:
            raise GscError(f"unknown variant {bad[0] if bad else variants!r}; variants: {', '.join(VARIANTS)}")
    twin_kw = {"predictor": predictor, **{k: channel.pop(k) for k in TWIN_KEYS}}
    if omega_n is not None:
        twin_kw["omega_n"] = omega_n
    cfg = ReplayConfig(channel=ChannelConfig(**{k: channel[k] for k in CHANNEL_KEYS}), twin=TwinConfig(**twin_kw),
                       threads=threads, header_bytes=header_bytes)
    for out in (json_out, trace_out):
        if out is not None and out.exists() and not force:
            raise GscError(f"{out} exists; pass --force to overwrite it")
    policies = {}
    for spec in policy_specs:
        from gsc_replay.policies.baselines import make_policy, parse_policy_spec  # noqa: PLC0415

        family, value = parse_policy_spec(spec)
        policies[f"fs_{family}@{value:g}"] = make_policy(family, value)
    if policies and chosen is None:
        chosen = list(VARIANTS)
    text = run_replay_command(log, (chosen or []) + list(policies) if policies else chosen,
                              list(range(seed_base, seed_base + n_seeds)), cfg, joint_topic,
                              json_out, trace_out, progress=_Progress("replay"), policies=policies)
    click.echo(text)


@main.command("train")
@click.option("--task", required=True, type=click.Choice(list(TASKS)), help="Task whose episodes to learn on.")
@click.option("--constraint", default="strict", show_default=True,
              help="strict, relaxed, or ANGLE_PCT,VELOCITY_PCT (allowed increase over Wireless, in %).")
@click.option("--dataset", "dataset_dir", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET,
              show_default=True, help="Dataset directory with a manifest.json.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run directory [default: runs/train/TASK_CONSTRAINT].")
@click.option("--episodes", type=click.IntRange(min=1), default=None, help="Training episodes [default: 20].")
@click.option("--parallel", type=click.IntRange(min=1), default=None, help="Twins per episode [default: 4].")
@click.option("--lr", type=float, default=None, help="Learning rate [default: 1e-4; the paper's is 1e-5].")
@click.option("--lagrangian", type=click.Choice(["pid", "integral"]), default="pid", show_default=True)
@click.option("--state", "state_layout", type=click.Choice(["paper", "staleness"]), default=None,
              help="Policy state: the paper's 15 inputs, or those and the slots since the last ACK (a departure, see PPDQNConfig.state) [default: staleness].")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Training seed.")
@click.option("--eval-seeds", type=click.IntRange(min=1), default=10, show_default=True,
              help="Held-out channel seeds for the evaluation.")
@handle_errors
def train_cmd(task, constraint, dataset_dir, out, episodes, parallel, lr, lagrangian, state_layout, seed,
              eval_seeds) -> None:
    """Train one PPDQN policy (Alg. PPDQN) on the dataset's training episodes and evaluate it on held-out ones."""
    from gsc_replay.policies.ppdqn import PPDQNConfig  # noqa: PLC0415
    from gsc_replay.results import parse_constraint  # noqa: PLC0415
    from gsc_replay.study.training import run_train  # noqa: PLC0415

    c = parse_constraint(constraint)
    kw = {"lagrangian": lagrangian, "seed": seed}
    for k, v in (("episodes", episodes), ("parallel", parallel), ("lr", lr), ("state", state_layout)):
        if v is not None:
            kw[k] = v
    cfg = PPDQNConfig(**kw)
    out = out or Path("runs/train") / f"{task}_{c.name.replace(',', '_').replace('(', '').replace(')', '')}"

    def show(rec):
        click.echo(f"  episode {rec['episode'] + 1:3d}/{cfg.episodes}  eps {rec['epsilon']:.3f}  "
                   f"lambda {rec['lambda1']:.3g}/{rec['lambda2']:.3g}  load -{rec['load_reduction_pct']:.1f}%  "
                   f"increase {rec['angle_increase_pct']:.5f}/{rec['velocity_increase_pct']:.5f} %", err=True)

    result = run_train(task, c, dataset_dir, out, cfg, eval_seeds=eval_seeds, progress=show)
    click.echo(f"trained in {result['train_wall_s']:.1f} s on {', '.join(result['train_episodes'])}; "
               f"evaluated on {', '.join(result['eval_episodes'])} x {eval_seeds} channel seeds")
    ev = result["evaluation"]
    p = ev["fs_ppdqn"]
    if "fs" not in ev:
        click.echo("  this log has no FS inputs (gripper, force): the policy gated the 28-byte joint-angle message")
    fs_txt = f"FS {ev['fs']['load_reduction_pct']:.2f}%" if "fs" in ev else "no FS"
    click.echo(f"  FS&PPDQN load reduction {p['load_reduction_pct']:.2f}% ({fs_txt}), "
               f"increase {p['angle_error_increase_pct']:.5f}/{p['velocity_error_increase_pct']:.5f} %, "
               f"constraint met on {p['constraint_met_fraction']:.0%} of {p['runs']} held-out runs")
    click.echo(f"wrote {out / 'policy.pt'}, {out / 'curves.json'}, {out / 'result.json'}")


@main.command()
@click.option("--constraints", default="strict,relaxed", show_default=True,
              help="Comma-separated: strict, relaxed, or ANGLE_PCT:VELOCITY_PCT pairs.")
@click.option("--tasks", default=",".join(TASKS), show_default=True, help="Comma-separated tasks.")
@click.option("--eval-seeds", type=click.IntRange(min=1), default=20, show_default=True,
              help="Held-out channel seeds per evaluation episode.")
@click.option("--dataset", "dataset_dir", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET,
              show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/sweep"), show_default=True,
              help="Run directory (a re-run reuses its finished stages).")
@click.option("--episodes", type=click.IntRange(min=1), default=None, help="Training episodes per policy [default: 20].")
@click.option("--parallel", type=click.IntRange(min=1), default=None, help="Twins per training episode [default: 4].")
@click.option("--state", "state_layout", type=click.Choice(["paper", "staleness"]), default=None,
              help="Policy state: the paper's 15 inputs, or those and the slots since the last ACK (a departure, see PPDQNConfig.state) [default: staleness].")
@click.option("--max-slots", type=click.IntRange(min=10), default=None,
              help="Use only the first N slots of every episode (smoke tests) [default: whole episodes].")
@click.option("--report-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the HTML report goes [default: reports/RUN-NAME].")
@click.option("--baselines", "baseline_list", default="periodic,delta,shadow,petc", show_default=True,
              help="Non-learning policies to tune per constraint and evaluate (periodic, delta, weber, shadow, petc; "
                   "'none' for the paper's variants only).")
@click.option("--header-bytes", type=click.IntRange(0, 65535), default=0, show_default=True,
              help="Per-packet overhead added to every transmission (0: the paper's payload-only accounting).")
@click.option("--jobs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Worker processes for the training and tuning stages (1: everything in this process).")
@click.option("--pareto", is_flag=True,
              help="Also trace load against error over each baseline's parameter and FS&PPDQN over --pareto-scales.")
@click.option("--pareto-scales", default="0.5,3,30", show_default=True,
              help="With --pareto: also train FS&PPDQN under these multiples of the strict constraint.")
@click.option("--distances", default="", help="Also evaluate every policy at these distances (m), e.g. 50,80,110,140.")
@click.option("--study", default="", help="Also evaluate every policy under: channels, acks, mismatch (comma-separated).")
@click.option("--train-seed", type=click.IntRange(min=0), default=None,
              help="Seed of the networks' initialisation, exploration and sampling [default: 0].")
@click.option("--test-dataset", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also evaluate every policy on all of this dataset's episodes (e.g. other recording seeds).")
@click.option("--study-seeds", type=click.IntRange(min=1), default=10, show_default=True,
              help="Held-out channel seeds per episode for --pareto, --distances and --study.")
@_channel_options
@_twin_options
@handle_errors
def sweep(constraints, tasks, eval_seeds, dataset_dir, out, episodes, parallel, state_layout, max_slots,
          report_dir, baseline_list, header_bytes, jobs, pareto, pareto_scales, distances, study, train_seed,
          test_dataset, study_seeds, **channel) -> None:
    """Wired, Wireless, FS and FS&PPDQN per constraint on every task: train, evaluate on held-out data, tabulate."""
    from gsc_replay.policies.ppdqn import PPDQNConfig  # noqa: PLC0415
    from gsc_replay.results import parse_constraint  # noqa: PLC0415
    from gsc_replay.study.sweep import SweepConfig, run_sweep  # noqa: PLC0415

    task_list = tuple(t.strip() for t in tasks.split(",") if t.strip())
    for t in task_list:
        if t not in TASKS:
            raise GscError(f"unknown task {t!r}; valid tasks: {', '.join(TASKS)}")
    cons = tuple(parse_constraint(c.strip().replace(":", ",")) for c in constraints.split(",") if c.strip())
    if not cons:
        raise GscError("no constraint given; use strict, relaxed or ANGLE_PCT:VELOCITY_PCT")
    kw = {k: v for k, v in (("episodes", episodes), ("parallel", parallel), ("state", state_layout),
                            ("seed", train_seed)) if v is not None}
    from gsc_replay.policies.baselines import FAMILIES  # noqa: PLC0415
    from gsc_replay.replay import ReplayConfig  # noqa: PLC0415

    fams = () if baseline_list.strip() == "none" else tuple(b.strip() for b in baseline_list.split(",") if b.strip())
    for b in fams:
        if b not in FAMILIES:
            raise GscError(f"unknown baseline {b!r}; baselines: {', '.join(FAMILIES)} or none")
    from gsc_replay.sim.channel import ChannelConfig  # noqa: PLC0415

    from gsc_replay.sim.twin import TwinConfig  # noqa: PLC0415

    rcfg = ReplayConfig(channel=ChannelConfig(**{k: channel[k] for k in CHANNEL_KEYS}),
                        twin=TwinConfig(**{k: channel[k] for k in TWIN_KEYS}), header_bytes=header_bytes)
    cfg = SweepConfig(task_list, cons, dataset_dir, eval_seeds, PPDQNConfig(**kw), rcfg,
                      max_slots=max_slots, baselines=fams, pareto=pareto, pareto_scales=_scales(pareto_scales),
                      distances=_distances(distances),
                      study=_study_names(study), study_seeds=study_seeds, jobs=jobs, test_dataset=test_dataset)
    results = run_sweep(cfg, out, log=lambda m: click.echo(m, err=True))
    from gsc_replay.study.report import write_report  # noqa: PLC0415
    from gsc_replay.study.sweep import tables  # noqa: PLC0415

    click.echo(tables(results)[0])
    click.echo(f"wrote {out / 'results.json'}, {out / 'results.md'}, {out / 'results.csv'} "
               f"({results['wall_s']['total (this invocation)']:.0f} s)")
    index = write_report(out, report_dir)
    click.echo(f"report: {index}")
    if results.get("failed"):
        _fail(f"{len(results['failed'])} task(s) failed: "
              + "; ".join(f"{k}: {v}" for k, v in results["failed"].items()))


def _number_list(text: str, what: str, example: str, valid: str, ok) -> tuple[float, ...]:
    """Comma-separated numbers, each passing ``ok``; a one-line error names the bad one and what is valid."""
    out = []
    for x in (t.strip() for t in text.split(",") if t.strip()):
        try:
            v = float(x)
        except ValueError:
            raise GscError(f"{what} {x!r} is not a number; give {example}") from None
        if not (math.isfinite(v) and ok(v)):
            raise GscError(f"{what} {x!r} is out of range; it must be {valid}")
        out.append(v)
    return tuple(out)


def _scales(text: str) -> tuple[float, ...]:
    return _number_list(text, "--pareto-scales value", "positive multiples such as 0.5,3,30", "in (0, 1000]",
                        lambda k: 0 < k <= 1000)


def _distances(text: str) -> tuple[float, ...]:
    return _number_list(text, "distance", "metres like 50,80,110", "> 0 m", lambda d: 0 < d < 1e6)


def _study_names(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    for n in names:
        if n not in ("channels", "acks", "mismatch"):
            raise GscError(f"unknown study {n!r}; studies: channels, acks, mismatch")
    return names


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "report_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Report directory [default: reports/RUN-NAME].")
@handle_errors
def report(run_dir: Path, report_dir: Path | None) -> None:
    """Render RUN_DIR's results store as a self-contained HTML report (never recomputes)."""
    from gsc_replay.study.report import write_report  # noqa: PLC0415

    if not run_dir.is_dir():
        raise GscError(f"run directory {run_dir} does not exist; give the --out directory of a sweep")
    click.echo(f"report: {write_report(run_dir, report_dir)}")


@main.group()
def dataset() -> None:
    """Build or verify a dataset directory of recorded episodes."""


@dataset.command("build")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET,
              show_default=True, help="Dataset directory.")
@click.option("--tasks", default=",".join(TASKS), show_default=True, help="Comma-separated tasks.")
@click.option("--seeds", default="0-4", show_default=True, help="Seeds, like 0-4 or 0,3,7.")
@click.option("--force", is_flag=True, help="Record every episode again, even those already matching.")
@handle_errors
def dataset_build(out: Path, tasks: str, seeds: str, force: bool) -> None:
    """Record TASKS x SEEDS episodes into a directory and write its manifest.json."""
    from gsc_replay.logs.dataset import build_dataset, parse_seeds  # noqa: PLC0415

    task_list = [t.strip() for t in tasks.split(",") if t.strip()]
    for t in task_list:
        if t not in TASKS:
            raise GscError(f"unknown task {t!r}; valid tasks: {', '.join(TASKS)}")

    def report(task, seed, path, outcome):
        state = "kept (matches manifest)" if outcome is None else ("ok" if outcome.success else "TASK FAILED")
        click.echo(f"  {task} seed {seed}: {path} {state}")

    manifest = build_dataset(out, task_list, parse_seeds(seeds), force=force, on_episode=report,
                             progress=_Progress("recording"))
    failed = [e["file"] for e in manifest["episodes"] if not e["success"]]
    click.echo(f"wrote {out / 'manifest.json'} ({len(manifest['episodes'])} episodes)")
    if failed:
        _fail(f"these episodes did not succeed at their task: {', '.join(failed)}")


@dataset.command("verify")
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET)
@click.option("--manifest", "manifest", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Check against this manifest.json instead of DIRECTORY's own.")
@handle_errors
def dataset_verify(directory: Path, manifest: Path | None) -> None:
    """Check every file of DIRECTORY against the sha256 in its manifest (or another one)."""
    from gsc_replay.logs.dataset import verify_dataset  # noqa: PLC0415

    results = verify_dataset(directory, manifest.parent if manifest else None)
    for r in results:
        click.echo(f"  {'ok ' if r['ok'] else 'BAD'} {r['file']} {r['why']}")
    bad = [r["file"] for r in results if not r["ok"]]
    if bad:
        _fail(f"{len(bad)} of {len(results)} files do not match the manifest")
    click.echo(f"all {len(results)} files match {manifest or directory / 'manifest.json'}")
