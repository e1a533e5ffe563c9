"""The ``gsc-replay`` command: thin click wiring over one library call per command.

Each command composes its options from the shared groups of :mod:`gsc_replay.cliopts` (one vocabulary:
``--seeds`` is a seed set, ``--constraint(s)`` one syntax, ``--train-seed``, the channel / twin / PPDQN
groups, ``--config FILE``), turns them into a config, calls the library, prints, and turns the library's own
exceptions into a one-line ``error: ...``. Exit status: 0 ok, 1 an error, 2 a usage error, 3 the command
ran and what it checked failed (``record``: the task; ``inspect``: the log is incomplete).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import shlex
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from gsc_replay import __version__
from gsc_replay import cliopts as O
from gsc_replay.cliopts import EXIT_FAILED, Cli, usage_errors
from gsc_replay.config import TASKS
from gsc_replay.env import MAX_THREADS
from gsc_replay.errors import GscError
from gsc_replay.policies.baselines import FAMILIES

DEFAULT_RECORD_DIR = Path("datasets/recorded")
DEFAULT_DATASET = Path("datasets/default")


F = TypeVar("F", bound=Callable[..., Any])


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(O.EXIT_ERROR)


def handle_errors(fn: F) -> F:
    """Report the toolkit's errors (and a missing optional dependency) in one line, exit 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except GscError as exc:
            _fail(str(exc))
        except OSError as exc:  # an I/O error no check foresaw (a disk failing, a file removed underneath): one line
            _fail(f"{exc.filename}: {exc.strerror}" if exc.filename and exc.strerror else " ".join(str(exc).split()))
        except ModuleNotFoundError as exc:
            if exc.name == "pybullet":
                _fail("recording needs PyBullet: pip install 'gsc-replay[sim]'")
            raise
        except KeyboardInterrupt:
            _fail("interrupted; nothing was written under the output name")

    return wrapper  # type: ignore[return-value]


class _Progress:
    """A progress bar on a terminal, nothing otherwise."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.bar: Any = None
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



@click.group(cls=Cli, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gsc-replay")
def main() -> None:
    """Record, replay and compare goal-oriented semantic communication for robot-arm digital twins.

    Exit status: 0 ok, 1 an error, 2 a usage error (bad option or value), 3 the command ran and what it
    checked failed (record: the task; inspect: the log is incomplete).
    """
    _terminate_as_interrupt()


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _terminate_as_interrupt() -> None:
    """SIGTERM (a job scheduler's stop, ``kill``) is handled as Ctrl-C: the one-line error, exit 1, temporary files
    removed, nothing partial under a final name, finished stages kept for a resume."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)


def _stop_on_signals(stop: threading.Event) -> Callable[[], None]:
    """Until the returned function is called, Ctrl-C and SIGTERM set ``stop`` (the stream ends at its next check)
    instead of raising KeyboardInterrupt wherever the main thread happens to be: raised inside a lock's release
    (``threading.Event.wait``), it leaves the lock half-released and surfaces as a RuntimeError with a traceback.
    A second signal raises KeyboardInterrupt, for a stream that does not stop."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, h in previous.items():
            signal.signal(sig, h)

    return restore


@main.command()
@O.task_option("Task to perform.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Recording seed (one episode): object start and sensor noise.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Output .mcap file [default: datasets/recorded/TASK_seedSEED.mcap].")
@click.option("--force", is_flag=True, help="Overwrite an existing output file (a regular file: a symlink, FIFO or "
                                           "device is never replaced).")
@O.sensor_profile_option()
@handle_errors
def record(task: str, seed: int, out: Path | None, force: bool, sensor_profile: str) -> None:
    """Record one 1 kHz episode of TASK with the PyBullet physical twin to an MCAP file (exit 3: task failed)."""
    from gsc_replay.logs.dataset import episode_filename
    from gsc_replay.recorders.record import check_task_seed, record_to_file
    from gsc_replay.recorders.sensors import load_sensor_profile

    with usage_errors():
        check_task_seed(task, seed)
        profile = load_sensor_profile(sensor_profile)
    out = out or DEFAULT_RECORD_DIR / episode_filename(task, seed)
    path, outcome, n = record_to_file(task, seed, out, force=force, progress=_Progress(f"{task} seed {seed}"),
                                      joint_sensor=profile)
    detail = ", ".join(f"{k} {v:.3f}" for k, v in outcome.detail.items())
    click.echo(f"wrote {path} ({n} slots, {n / 1000:.3f} s, {path.stat().st_size / 1e6:.2f} MB); "
               f"task {'succeeded' if outcome.success else 'FAILED'}: {detail}")
    if not outcome.success:
        sys.exit(EXIT_FAILED)


@main.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--joint-topic", default=None, help="JointState topic to use [default: the first one].")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--sensor-stats", is_flag=True,
              help="Also measure the joint stream: angle and velocity noise at rest, |v - bd| in motion, missing "
                   "samples, against a real Franka's.")
@handle_errors
def inspect(log: Path, joint_topic: str | None, as_json: bool, sensor_stats: bool) -> None:
    """Summarise LOG (an MCAP, a ROS 1 .bag, a ROS 2 .db3 or bag directory): topics, counts, rate, duration,
    gaps, phases (exit 3: the log is incomplete)."""
    from gsc_replay.logs.inspect import inspect_log
    from gsc_replay.logs.sensor_stats import render_sensor_stats

    summary = inspect_log(log, joint_topic=joint_topic, sensor_stats=sensor_stats)
    stats = summary.get("sensor_stats")
    if summary["complete"] and stats is not None and all(f["value"] is None for f in stats["figures"].values()):
        _fail(f"sensor stats: nothing could be measured: {stats['not_computed']}")
    if as_json:
        from gsc_replay.loaders import json_text

        click.echo(json_text(summary))  # standard JSON: a figure not measured (NaN) is null
    else:
        click.echo(render_inspect(summary) + ("" if stats is None else "\n" + render_sensor_stats(stats)))
    if not summary["complete"]:
        sys.exit(EXIT_FAILED)


main.add_command(inspect, name="info")  # as ROS users type it (``ros2 bag info``)


def render_inspect(s: dict[str, Any]) -> str:
    """The text form of an inspect summary."""
    lines = [f"{s['file']}  ({s['size_bytes'] / 1e6:.2f} MB, {s['messages']} messages, {s['duration_s']:.3f} s)"]
    if not s["complete"]:
        lines.append(f"  WARNING: {s['error']}")
        lines.append(f"  readable: {s['messages']} messages from {s['start_ns']} to {s['end_ns']} ns")
    ep = s.get("episode") or {}
    if ep:
        lines.append(f"  episode: task {ep.get('task')}, seed {ep.get('seed')}, success {ep.get('success')}"
                     f" ({ep.get('success_detail', '')}), format v{ep.get('format_version')}")
    wide = max([26, *map(len, s["topics"])])  # a robot's topic names run longer than ours
    lines.append(f"  {'topic':{wide}s} {'type':34s} {'count':>7s} {'rate Hz':>9s} {'step ms':>8s} {'max ms':>8s} "
                 f"{'gaps':>5s}")
    for name, t in s["topics"].items():
        rate = f"{t['rate_hz']:.1f}" if t.get("rate_hz") else "-"
        step = f"{t['median_step_ms']:.3f}" if "median_step_ms" in t else "-"
        mx = f"{t['max_step_ms']:.3f}" if "max_step_ms" in t else "-"
        gaps = str(t.get("gaps", "-"))
        lines.append(f"  {name:{wide}s} {t['type']:34s} {t['count']:7d} {rate:>9s} {step:>8s} {mx:>8s} {gaps:>5s}")
    if s["joint_names"]:
        lines.append(f"  joints ({s['joint_topic']}): {', '.join(s['joint_names'])}")
    if s.get("truth_topic"):
        n_truth = s["topics"][s["truth_topic"]]["count"]
        lines.append(f"  ground truth: {s['truth_topic']} ({n_truth} messages); replay measures every error "
                     "against it")
    else:
        lines.append("  ground truth: none; replay measures errors against the smoothed readings "
                     "(--error-reference)")
    if s["phases"]:
        lines.append("  phases:")
        for ph in s["phases"]:
            lines.append(f"    {ph['start_s']:7.3f}-{ph['end_s']:7.3f} s  {ph['phase']:12s} {ph['messages']:6d} slots")
    return "\n".join(lines)


REPLAY_PATHS = {**O.CHANNEL_PATHS, **O.TWIN_PATHS, "threads": "threads", "urdf": "urdf"}
"""Flags of ``replay`` -> fields of ReplayConfig."""


@main.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--variant", "variants", default=None, metavar="V,V",
              help="Comma-separated: wired, wireless, fs [default: all the log's topics allow].")
@O.seeds_option("0-19", "Channel seeds (one channel realisation each)")
@click.option("--joint-topic", default=None, help="JointState topic [default: /joint_states or the only one].")
@click.option("--remap", "remaps", multiple=True, metavar="TOPIC=LOG_TOPIC",
              help="Read gsc-replay's TOPIC from the log's LOG_TOPIC (repeatable): /joint_states, /gripper/width "
                   "(Float64, or a JointState's two finger joints), /gripper/closed (Bool), /gripper/contact_force "
                   "(WrenchStamped), /object/pose, /task/phase, /ground_truth/joint_states (docs/own-bags.md).")
@click.option("--task", default=None, metavar="TASK",
              help="The task the log records, which FS needs: pick_place, pick_toss or push_pull [default: the "
                   "log's own metadata; a robot's bag has none].")
@O.urdf_option
@click.option("--out", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the results (JSON) here.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON instead of the table.")
@click.option("--trace-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the per-slot trace (Parquet) here.")
@O.channel_options
@O.twin_options
@click.option("--threads", type=click.IntRange(min=1, max=MAX_THREADS), default=2, show_default=True,
              help="Threads for the twin's dynamics.")
@click.option("--policy", "policy_specs", multiple=True, metavar="FAMILY=VALUE",
              help="Also replay a non-learning policy on top of FS: periodic=K, delta=RAD, weber=K, shadow=THETA, "
                   "petc=K (repeatable).")
@O.config_option("ReplayConfig (channel, fs, twin, threads, header_bytes)")
@click.option("--mcap-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the replay as a ROS 2 MCAP here (for Foxglove): the log's topics and, per variant, its "
                   "twin under channel seed --mcap-seed (`gsc-replay foxglove-layout` prints a layout for it).")
@click.option("--mcap-seed", "mcap_seed", type=int, default=None,
              help="With --mcap-out: the channel seed of its twins, one of --seeds [default: the first].")
@O.max_slots_option()
@click.option("--force", is_flag=True, help="Overwrite existing --out / --trace-out / --mcap-out files (regular "
                                           "files: a symlink, FIFO or device is never replaced).")
@click.pass_context
@handle_errors
def replay(ctx: click.Context, log: Path, variants: str | None, seeds: tuple[int, ...], joint_topic: str | None,
           remaps: tuple[str, ...], task: str | None, json_out: Path | None, as_json: bool, trace_out: Path | None,
           policy_specs: tuple[str, ...], config_file: Path | None, mcap_out: Path | None, mcap_seed: int | None,
           max_slots: int | None, force: bool, **_options: Any) -> None:
    """Replay LOG through the Wired, Wireless and FS baselines into the Pinocchio digital twin."""
    from gsc_replay.fsutil import check_output_target
    from gsc_replay.replay import VARIANTS, ReplayConfig
    from gsc_replay.study.replay_io import run_replay_command

    chosen, policies = _variants_and_policies(variants, policy_specs)
    if mcap_seed is not None and mcap_out is None:
        raise click.UsageError("--mcap-seed picks the twins of --mcap-out; give --mcap-out too, or leave it out")
    if force and not (json_out or trace_out or mcap_out):
        raise click.UsageError("--force overwrites --out, --trace-out or --mcap-out; give one, or leave it out")
    cfg = O.build_config(ReplayConfig, ctx, REPLAY_PATHS, config_file)
    cfg.robot_description()  # a --urdf that is not a 7-joint arm with two fingers: refused before any work
    for out in (json_out, trace_out, mcap_out):
        if out is not None:
            check_output_target(out)  # a link or a device: --force would not help
        if out is not None and out.exists() and not force:
            raise GscError(f"{out} exists; pass --force to overwrite it")
    if policies and chosen is None:
        chosen = list(VARIANTS)
    text = run_replay_command(log, (chosen or []) + list(policies) if policies else chosen,
                              list(seeds), cfg, joint_topic,
                              json_out, trace_out, progress=_Progress("replay"), policies=policies,
                              mcap_out=mcap_out, mcap_seed=mcap_seed, head=max_slots,
                              warn=lambda m: click.echo(f"warning: {m}", err=True), remaps=remaps, task=task,
                              as_json=as_json)
    click.echo(text)


def _variants_and_policies(variants: str | None, policy_specs: tuple[str, ...]) -> tuple[list[str] | None, dict]:
    """``--variant`` and ``--policy`` of replay and serve: the chosen baselines (None: the default) and the
    policies by variant name; a usage error (exit 2) for an unknown name."""
    from gsc_replay.policies.baselines import make_policy, parse_policy_spec
    from gsc_replay.replay import VARIANTS

    chosen = None
    with usage_errors():
        if variants is not None:
            chosen = [v.strip() for v in variants.split(",") if v.strip()]
            bad = [v for v in chosen if v not in VARIANTS]
            if bad or not chosen:
                raise GscError(f"unknown variant {bad[0] if bad else variants!r}; variants: {', '.join(VARIANTS)}")
        policies = {}
        for spec in policy_specs:
            family, value = parse_policy_spec(spec)
            policies[f"fs_{family}@{value:g}"] = make_policy(family, value)
    return chosen, policies


@main.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--variant", "variants", default=None, metavar="V,V",
              help="Comma-separated: wired, wireless, fs [default: all the log's topics allow].")
@click.option("--seed", type=int, default=0, show_default=True, help="Channel seed of every twin.")
@click.option("--speed", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="Log seconds per wall second (1: real time); a warning says so when the machine cannot keep up.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on (0.0.0.0: every one).")
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True, help="TCP port.")
@click.option("--rate-hz", type=click.FloatRange(1, 1000), default=100.0, show_default=True,
              help="Publication rate of the per-slot topics (the log's own rate is 1000 Hz).")
@O.max_slots_option()
@click.option("--joint-topic", default=None, help="JointState topic [default: /joint_states or the only one].")
@O.channel_options
@O.twin_options
@click.option("--threads", type=click.IntRange(min=1, max=MAX_THREADS), default=1, show_default=True,
              help="Threads for the twin's dynamics (a few twins: 1 is fastest).")
@click.option("--policy", "policy_specs", multiple=True, metavar="FAMILY=VALUE",
              help="Also stream a non-learning policy on top of FS (as replay --policy; repeatable).")
@O.config_option("ReplayConfig (channel, fs, twin, threads, header_bytes)")
@click.pass_context
@handle_errors
def serve(ctx: click.Context, log: Path, variants: str | None, seed: int, speed: float, host: str, port: int,
          rate_hz: float, max_slots: int | None, joint_topic: str | None, policy_specs: tuple[str, ...],
          config_file: Path | None, **_options: Any) -> None:
    """Replay LOG live through the Foxglove WebSocket protocol (open ws://HOST:PORT in Foxglove); Ctrl-C stops."""
    from gsc_replay.replay import VARIANTS, ReplayConfig
    from gsc_replay.study.live import serve_replay

    chosen, policies = _variants_and_policies(variants, policy_specs)
    if policies and chosen is None:
        chosen = list(VARIANTS)
    cfg = O.build_config(ReplayConfig, ctx, REPLAY_PATHS, config_file)
    with O.usage_errors():
        no_urdf(cfg, "serve")

    def ready(bound: int) -> None:
        click.echo(f"serving ws://{host}:{bound} (Foxglove: Open connection, Foxglove WebSocket; layout: "
                   f"`gsc-replay foxglove-layout`); streaming starts when a client subscribes; Ctrl-C stops",
                   err=True)

    stop = threading.Event()
    restore = _stop_on_signals(stop)
    try:
        stats = serve_replay(log, (chosen or []) + list(policies) if policies else chosen, seed, cfg, speed=speed,
                             host=host, port=port, max_slots=max_slots, rate_hz=rate_hz, joint_topic=joint_topic,
                             policies=policies, on_ready=ready, warn=lambda m: click.echo(f"warning: {m}", err=True),
                             stop=stop)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the handlers were set
        click.echo("stopped", err=True)
        return
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("foxglove"):
            raise GscError("serve needs foxglove-sdk: pip install 'gsc-replay[viz]'") from None
        raise
    finally:
        restore()
    if stop.is_set():
        click.echo("stopped", err=True)
        return
    click.echo(f"streamed {stats['slots']} slots ({stats['log_s']:.3f} s of log) in {stats['wall_s']:.3f} s: "
               f"{stats['speed']:.2f}x real time, {stats['messages']} messages")


@main.command("foxglove-layout")
@click.option("--variant", "variants", default=None, metavar="V,V",
              help="Comma-separated variants of the replay (e.g. wired,wireless,fs_periodic@4) [default: the "
                   "shipped layout, for wired, wireless, fs]; building another needs the viz extra.")
@handle_errors
def foxglove_layout(variants: str | None) -> None:
    """Print the Foxglove layout for replay files (--mcap-out) and `serve`: 3D arms, errors, load, phase."""
    from gsc_replay.study.foxglove_layout import build_layout, shipped_layout

    if variants is None:
        click.echo(shipped_layout(), nl=False)
        return
    chosen = [v.strip() for v in variants.split(",") if v.strip()]
    if not chosen:
        raise GscError("--variant names no variant")
    try:
        click.echo(build_layout(chosen))
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("foxglove"):
            raise GscError("building a layout needs foxglove-sdk: pip install 'gsc-replay[viz]'") from None
        raise


TRAIN_PATHS = {"constraint": "constraint", "dataset_dir": "dataset", "eval_seeds": "eval_seeds",
               **O.prefixed("ppdqn.", O.PPDQN_PATHS), **O.prefixed("replay.", O.CHANNEL_PATHS, O.TWIN_PATHS)}
"""Flags of ``train`` -> fields of :class:`gsc_replay.cliopts.TrainConfig`."""


@main.command("train")
@O.task_option("Task whose episodes to learn on.")
@O.constraint_option()
@click.option("--dataset", "dataset_dir", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET,
              show_default=True, help="Dataset directory with a manifest.json.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run directory [default: runs/train/TASK_CONSTRAINT].")
@O.ppdqn_options
@O.count_option("--eval-seeds", 10, "held-out channel seeds per evaluation episode")
@O.channel_options
@O.twin_options
@O.config_option("train's config (constraint, dataset, eval_seeds, tables ppdqn and replay)")
@click.pass_context
@handle_errors
def train_cmd(ctx: click.Context, task: str, out: Path | None, config_file: Path | None, **_options: Any) -> None:
    """Train one PPDQN policy (Alg. PPDQN) on the dataset's training episodes and evaluate it on its validation
    episodes (the test split is read only by 'sweep --final')."""
    from gsc_replay.study.training import run_train

    cfg = O.build_config(O.TrainConfig, ctx, TRAIN_PATHS, config_file)
    with O.usage_errors():
        no_urdf(cfg.replay, "train")
    _complete_if_needed(cfg.dataset)
    c = cfg.constraint
    out = out or Path("runs/train") / f"{task}_{c.name.replace(',', '_').replace('(', '').replace(')', '')}"
    from gsc_replay.fsutil import ensure_dir

    ensure_dir(out)  # an output that cannot be written is refused before minutes of training

    def show(rec: dict[str, Any]) -> None:
        click.echo(f"  episode {rec['episode'] + 1:3d}/{cfg.ppdqn.episodes}  eps {rec['epsilon']:.3f}  "
                   f"lambda {rec['lambda1']:.3g}/{rec['lambda2']:.3g}  load -{rec['load_reduction_pct']:.1f}%  "
                   f"increase {rec['angle_increase_pct']:.5f}/{rec['velocity_increase_pct']:.5f} %", err=True)

    result = run_train(task, c, cfg.dataset, out, cfg.ppdqn, cfg.replay, eval_seeds=cfg.eval_seeds, progress=show)
    click.echo(f"trained in {result['train_wall_s']:.1f} s on {', '.join(result['train_episodes'])}; "
               f"evaluated on {', '.join(result['eval_episodes'])} x {cfg.eval_seeds} channel seeds")
    ev = result["evaluation"]
    p = ev["fs_ppdqn"]
    if "fs" not in ev:
        click.echo("  this log has no FS inputs (gripper, force): the policy gated the 28-byte joint-angle message")
    fs_txt = f"FS {ev['fs']['load_reduction_pct']:.2f}%" if "fs" in ev else "no FS"
    click.echo(f"  FS&PPDQN load reduction {p['load_reduction_pct']:.2f}% ({fs_txt}), "
               f"increase {p['angle_error_increase_pct']:.5f}/{p['velocity_error_increase_pct']:.5f} %, "
               f"constraint met on {p['constraint_met_fraction']:.0%} of {p['runs']} held-out runs")
    click.echo(f"wrote {out / 'policy.pt'}, {out / 'curves.json'}, {out / 'result.json'}")


SWEEP_PATHS = {"tasks": "tasks", "constraints": "constraints", "dataset_dir": "dataset", "eval_seeds": "eval_seeds",
               "max_slots": "max_slots", "baseline_list": "baselines", "jobs": "jobs", "pareto": "pareto",
               "pareto_scales": "pareto_scales", "distances": "distances", "study": "study",
               "study_seeds": "study_seeds", "test_dataset": "test_dataset", "train_seeds": "train_seeds",
               **O.prefixed("ppdqn.", O.PPDQN_PATHS), **O.prefixed("replay.", O.CHANNEL_PATHS, O.TWIN_PATHS)}
"""Flags of ``sweep`` -> fields of SweepConfig."""


def _list_callback(parse: Callable[[str], tuple[Any, ...]]) -> Callable[[click.Context, click.Parameter, Any], Any]:
    def callback(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        if value is None or isinstance(value, tuple):
            return value
        try:
            return parse(value)
        except GscError as exc:
            raise click.BadParameter(str(exc), ctx, param) from None
    return callback


def check_sweep_config(cfg: Any) -> None:
    """The checks the sweep's flags make, on a config however it was given (flags or ``--config``).

    Raises:
        GscError: an unknown task, baseline or study, or a Pareto scale or distance out of range.
    """
    if not cfg.tasks or not cfg.constraints:
        raise GscError("a sweep needs at least one task and one constraint")
    for t in cfg.tasks:
        if t not in TASKS:
            raise GscError(f"unknown task {t!r}; valid tasks: {', '.join(TASKS)}")
    _baseline_names(",".join(cfg.baselines) or "none")
    _study_names(",".join(cfg.study))
    _scales(",".join(repr(x) for x in cfg.pareto_scales))
    _distances(",".join(repr(x) for x in cfg.distances))
    no_urdf(cfg.replay, "sweep")


def no_urdf(cfg: Any, verb: str) -> None:
    """Refuse a robot description set by ``--config`` for a verb that reads logs as the Panda's (only ``replay``
    and ``evaluate`` match a log's joints to a URDF's).

    Raises:
        GscError: naming the verb and the verbs that take ``--urdf``.
    """
    if getattr(cfg, "urdf", None) is not None:
        raise GscError(f"{verb} replays the Panda's logs only: urdf ({cfg.urdf}) is taken by replay --urdf and "
                       "evaluate --urdf; remove it from the config")


def _baseline_names(text: str) -> tuple[str, ...]:
    fams = () if text.strip() == "none" else tuple(b.strip() for b in text.split(",") if b.strip())
    for b in fams:
        if b not in FAMILIES:
            raise GscError(f"unknown baseline {b!r}; baselines: {', '.join(FAMILIES)} or none")
    return fams


def _number_list(text: str, what: str, example: str, valid: str, ok: Callable[[float], bool]) -> tuple[float, ...]:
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
    return _number_list(text, "value", "positive multiples such as 0.5,3,30", "in (0, 1000]",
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
@O.constraints_option()
@O.tasks_option()
@O.count_option("--eval-seeds", 20, "held-out channel seeds per evaluation episode")
@click.option("--dataset", "dataset_dir", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET,
              show_default=True, help="Dataset directory with a manifest.json.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/sweep"), show_default=True,
              help="Run directory (a re-run reuses its finished stages).")
@O.ppdqn_options
@click.option("--max-slots", type=click.IntRange(min=10), default=None,
              help="Use only the first N slots of every episode (smoke tests) [default: whole episodes].")
@click.option("--report-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the HTML report goes [default: reports/RUN-NAME].")
@click.option("--baselines", "baseline_list", default="periodic,delta,shadow,petc", show_default=True,
              callback=_list_callback(_baseline_names), metavar="B,B",
              help="Comma-separated: non-learning policies to tune per constraint and evaluate (periodic, delta, "
                   "weber, shadow, petc; 'none' for the paper's variants only).")
@click.option("--jobs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Worker processes for the training and tuning stages (1: everything in this process).")
@click.option("--train-seeds", type=click.IntRange(min=1), default=3, show_default=True,
              help="Train every learned cell this many times (training seeds 0..N-1); figures are the mean across "
                   "seeds with a two-way (seeds x episodes) bootstrap interval.")
@click.option("--final", is_flag=True,
              help="Evaluate on the test split: the final run of a revision of the settings, recorded in --ledger "
                   "[default: evaluate on the validation split and say so].")
@click.option("--ledger", type=click.Path(dir_okay=False, path_type=Path), default=Path("reports/test-ledger.json"),
              show_default=True, help="With --final: the test ledger the run is recorded in (it must exist).")
@click.option("--pareto", is_flag=True,
              help="Also trace load against error over each baseline's parameter and FS&PPDQN over --pareto-scales.")
@click.option("--pareto-scales", default="0.5,3,30", show_default=True, callback=_list_callback(_scales),
              metavar="X,X", help="Comma-separated: with --pareto, also train FS&PPDQN under these multiples of the "
                                  "strict constraint.")
@click.option("--distances", default="", callback=_list_callback(_distances), metavar="M,M",
              help="Comma-separated: also evaluate every policy at these distances (m), e.g. 50,80,110,140.")
@click.option("--study", default="", callback=_list_callback(_study_names), metavar="S,S",
              help="Comma-separated: also evaluate every policy under channels, acks, mismatch.")
@click.option("--test-dataset", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also evaluate every policy on all of this dataset's episodes (e.g. other recording seeds).")
@O.count_option("--study-seeds", 10, "held-out channel seeds per episode for --pareto, --distances and --study")
@O.channel_options
@O.twin_options
@O.config_option("SweepConfig (a sweep's results.json re-runs it)")
@O.executor_options()
@click.pass_context
@handle_errors
def sweep(ctx: click.Context, out: Path, report_dir: Path | None, config_file: Path | None, executor: str,
          address: str | None, final: bool, ledger: Path, **_options: Any) -> None:
    """Wired, Wireless, FS and FS&PPDQN per constraint on every task: train, evaluate on the validation split
    (or, with --final, on the test split, recorded in the test ledger), tabulate."""
    from dataclasses import replace

    from gsc_replay.study.report import write_report
    from gsc_replay.study.sweep import SweepConfig, check_train_seeds, final_read_cells, run_sweep, tables

    where = O.executor_config(executor, address)
    cfg = replace(O.build_config(SweepConfig, ctx, SWEEP_PATHS, config_file, check=check_sweep_config), final=final)
    check_train_seeds(cfg.train_seeds)
    from gsc_replay.fsutil import check_outputs

    # the report is written after hours of sweeping: its directory must be writable before the first stage
    check_outputs([], [(report_dir or Path("reports") / out.resolve().name) / "index.html"])
    read = None
    if final:
        from gsc_replay.provenance import provenance
        from gsc_replay.study.ledger import check_ledger, record_read

        check_ledger(ledger)  # a missing or hand-edited ledger stops the run before anything is read
    _complete_if_needed(cfg.dataset)
    if cfg.test_dataset is not None:
        _complete_if_needed(cfg.test_dataset)
    if final:
        cells, episodes = final_read_cells(cfg)
        read = record_read(ledger, revision=provenance().get("git_revision"), command=_command_line(ctx),
                           dataset=str(cfg.dataset), out=str(out), cells=cells, episodes=episodes)
        click.echo(f"final run: test read recorded as entry {read['n']} of {ledger}", err=True)
    results = run_sweep(cfg, out, log=lambda m: click.echo(m, err=True), command=_command_line(ctx), executor=where)
    if read is not None:
        from gsc_replay.study.ledger import record_result

        done = record_result(ledger, read, out / "results.json")
        click.echo(f"final run: store recorded as entry {done['n']} of {ledger} (results.json sha256 "
                   f"{done['results_sha256'][:12]}...)", err=True)
    click.echo(tables(results)[0])
    click.echo(f"wrote {out / 'results.json'}, {out / 'results.md'}, {out / 'results.csv'} "
               f"({results['wall_s']['total (this invocation)']:.0f} s)")
    index = write_report(out, report_dir)
    click.echo(f"report: {index}")
    if results.get("failed"):
        _fail(f"{len(results['failed'])} task(s) failed: "
              + "; ".join(f"{k}: {v}" for k, v in results["failed"].items()))


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--eval-seeds", "seeds", type=click.IntRange(min=1, max=100_000), default=None,
              help="Count: channel seeds per log (seeds 0 .. N-1) [default: the sweep's evaluation seeds].")
@click.option("--task", type=click.Choice(TASKS), default=None,
              help="Whose policies replay the logs [default: each log's own task, or the run's only task].")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory, a results store [default: runs/evaluate-RUN-NAME].")
@click.option("--report-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the HTML report goes [default: reports/OUT-NAME].")
@click.option("--max-slots", type=click.IntRange(min=10), default=None,
              help="Use only the first N slots of every log (smoke tests) [default: whole logs].")
@click.option("--force", is_flag=True, help="Replace the results store --out already holds (another evaluation's).")
@click.option("--remap", "remaps", multiple=True, metavar="TOPIC=LOG_TOPIC",
              help="Read the toolkit's TOPIC (e.g. /gripper/width) from the logs' LOG_TOPIC (repeatable; as replay's).")
@O.urdf_option
@click.option("--final", is_flag=True,
              help="Allow episodes of a dataset's test split among LOGS: a test read, recorded in --ledger.")
@click.option("--ledger", type=click.Path(dir_okay=False, path_type=Path), default=Path("reports/test-ledger.json"),
              show_default=True, help="With --final: the test ledger the read is recorded in (it must exist).")
@handle_errors
def evaluate(run_dir: Path, logs: tuple[Path, ...], seeds: int | None, task: str | None, out: Path | None,
             report_dir: Path | None, max_slots: int | None, force: bool, remaps: tuple[str, ...], urdf: str | None,
             final: bool, ledger: Path) -> None:
    """Every policy a sweep trained or tuned in RUN_DIR, with Wired, Wireless and FS, on LOGS (log files or
    dataset directories; robot bags of joint states alone too): the same tables, JSON and report."""
    from gsc_replay.results import ResultsStore
    from gsc_replay.study.evaluate import (
        check_store_outputs,
        collect_episodes,
        run_evaluate,
        test_split_episodes,
    )
    from gsc_replay.study.report import write_report
    from gsc_replay.study.tables import store_tables

    if not (run_dir / "results.json").is_file():
        raise GscError(f"{run_dir} is not a sweep's run directory (no results.json); give a sweep's --out")
    store = ResultsStore.load(run_dir / "results.json")
    replay_cfg = O.replay_config_of_store(store.config, str(run_dir / "results.json"))
    if urdf is not None:  # the logs' robot, not the Panda: checked before any work
        replay_cfg = dataclasses.replace(replay_cfg, urdf=urdf)
    desc = replay_cfg.robot_description()
    n = seeds or len(store.config.get("eval_seeds", [])) or 20
    out = out if out is not None else Path("runs") / f"evaluate-{run_dir.resolve().name}"
    if out.resolve() == run_dir.resolve():
        raise GscError(f"--out {out} is the run directory itself; its results.json would be replaced: give another")
    check_store_outputs(out, force)
    from gsc_replay.fsutil import ensure_dir

    # the outputs proven writable before any replay (under a regular file, /proc, a read-only filesystem)
    ensure_dir(out)
    if report_dir is not None:
        ensure_dir(report_dir)
    from gsc_replay.logs.trajectory import TopicMap

    topics = TopicMap.from_remaps(remaps)
    if desc is not None:
        topics = dataclasses.replace(topics, joint_names=desc.joint_names)
    tests = test_split_episodes(collect_episodes(logs, store, task, topics))
    read = None
    if tests and not final:
        raise GscError(f"{len(tests)} of the logs are episodes of a dataset's test split (the first: "
                       f"{tests[0].path}); evaluating them is a test read: pass --final to record it in the test "
                       "ledger, or evaluate other episodes")
    if final:
        from gsc_replay.provenance import provenance
        from gsc_replay.study.ledger import record_read

        read = record_read(ledger, revision=provenance().get("git_revision"),
                           command=_command_line(click.get_current_context()), dataset=", ".join(map(str, logs)),
                           out=str(out), cells=[f"evaluate {run_dir}"], episodes=[e.path.name for e in tests])
        click.echo(f"final run: test read recorded as entry {read['n']} of {ledger}", err=True)
    res = run_evaluate(run_dir, logs, out, replay_cfg, n, task, log=lambda m: click.echo(m, err=True),
                       max_slots=max_slots, command=_command_line(click.get_current_context()), force=force,
                       topics=topics)
    if read is not None:
        from gsc_replay.study.ledger import record_result

        record_result(ledger, read, out / "results.json")
    click.echo(store_tables(res)[0])
    click.echo(f"wrote {out / 'results.json'}, {out / 'results.md'}, {out / 'results.csv'}")
    click.echo(f"report: {write_report(out, report_dir)}")


def _command_line(ctx: click.Context) -> str:
    """The command line that runs this command: the process's own arguments when it is ``gsc-replay``, else the
    command and the parameters given on its command line, rebuilt (a call from Python, e.g. a test)."""
    me = Path(sys.argv[0])
    if me.name == "gsc-replay" or (me.name == "__main__.py" and me.parent.name == "gsc_replay"):
        return shlex.join(["gsc-replay", *sys.argv[1:]])
    words = ["gsc-replay", ctx.info_name or "?"]
    for p in ctx.command.params:
        if p.name is None or ctx.get_parameter_source(p.name) != click.core.ParameterSource.COMMANDLINE:
            continue
        v = ctx.params.get(p.name)
        vals = list(v) if isinstance(v, tuple) else [v]
        if isinstance(p, click.Argument):
            words += [str(x) for x in vals]
        elif isinstance(p, click.Option) and p.is_flag:
            words.append(p.opts[0])
        else:
            words += [p.opts[0], ",".join(str(getattr(x, "name", x)) for x in vals)]
    return shlex.join(words)


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--report-dir", "--out", "report_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Report directory [default: reports/RUN-NAME].")
@click.option("--markdown", is_flag=True,
              help="Print the store's tables as Markdown, headed by the command, revision and machine that made "
                   "them (for a README), instead of writing the HTML report.")
@handle_errors
def report(run_dir: Path, report_dir: Path | None, markdown: bool) -> None:
    """Render RUN_DIR's results store as a self-contained HTML report (never recomputes)."""
    from gsc_replay.study.report import load_results, markdown_from_store, write_report

    if not run_dir.is_dir():
        raise GscError(f"run directory {run_dir} does not exist; give the --out directory of a sweep")
    if markdown:
        click.echo(markdown_from_store(load_results(run_dir), run_dir), nl=False)
        return
    click.echo(f"report: {write_report(run_dir, report_dir)}")


@main.command("numerics")
def numerics_command() -> None:
    """Whether this command computes with portable numerics (the same bytes and numbers on any x86-64 CPU), and
    the shell lines that start other processes so (a Ray node, a notebook server, a script)."""
    from gsc_replay import numerics

    click.echo(f"# {numerics.status().describe()}")
    for line in numerics.shell_lines():
        click.echo(line)


@main.group()
def ledger() -> None:
    """The test ledger: every run that read a dataset's test split (sweep --final), as a hash chain."""


@ledger.command("init")
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path), default=Path("reports/test-ledger.json"))
@handle_errors
def ledger_init(path: Path) -> None:
    """Start an empty ledger at PATH (never over an existing one)."""
    from gsc_replay.study.ledger import init_ledger

    init_ledger(path)
    click.echo(f"wrote {path} (no entries)")


@ledger.command("check")
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path), default=Path("reports/test-ledger.json"))
@click.option("--store", "stores", multiple=True, type=click.Path(file_okay=False, path_type=Path),
              help="A results store (directory) that must be a final run's, unchanged since (repeatable).")
@handle_errors
def ledger_check(path: Path, stores: tuple[Path, ...]) -> None:
    """Check the ledger's chain, list its test reads, and name the entry of each --store."""
    from gsc_replay.study.ledger import LedgerError, check_ledger, entry_of_store, reads

    entries = check_ledger(path)
    for e in reads(entries):
        click.echo(f"entry {e['n']}: {e['date']} test read at {str(e.get('revision'))[:12]} "
                   f"({len(e.get('cells', []))} cells, {len(e.get('test_episodes', []))} episodes): {e.get('command')}")
    for st in stores:
        got = entry_of_store(entries, st / "results.json") if (st / "results.json").is_file() else None
        if got is None:
            raise LedgerError(f"{st}/results.json is not the store of any final run in {path} (not a final run's, "
                              "or changed since it was recorded)")
        click.echo(f"{st}: entry {got['n']} (the store of the read in entry {got['of']})")
    click.echo(f"{path}: {len(entries)} entries, chain intact, {len(reads(entries))} test reads")


@main.group()
def dataset() -> None:
    """Build or verify a dataset directory of recorded episodes."""


@dataset.command("build")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET,
              show_default=True, help="Dataset directory.")
@O.tasks_option()
@O.seeds_option("0-4", "Recording seeds (one episode per task and seed)")
@click.option("--force", is_flag=True, help="Record every episode again, even those already matching.")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Episodes recorded in parallel processes [default: the number of CPUs, at most the episodes].")
@O.sensor_profile_option()
@click.option("--split", "splits", type=O.SplitType(), multiple=True,
              help="A named split of the seeds, e.g. --split train=0-7 --split validation=8-11 --split test=12-15 "
                   "(each entry of the manifest then names its split).")
@click.option("--bundled", type=O.SeedSet(), default=None,
              help="Seeds whose files are kept with the dataset (the rest: `dataset complete` records them).")
@O.executor_options()
@handle_errors
def dataset_build(out: Path, tasks: tuple[str, ...], seeds: tuple[int, ...], force: bool,
                  jobs: int | None, sensor_profile: str, splits: tuple, bundled: tuple[int, ...] | None,
                  executor: str, address: str | None) -> None:
    """Record TASKS x SEEDS episodes into a directory and write its manifest.json."""
    from gsc_replay.recorders.build import build_dataset
    from gsc_replay.recorders.record import check_task_seed
    from gsc_replay.recorders.sensors import load_sensor_profile

    where = O.executor_config(executor, address)
    with usage_errors():
        for s in seeds:
            check_task_seed(tasks[0], s)
        profile = load_sensor_profile(sensor_profile)
        split_map = dict(splits) if splits else None
        if split_map is not None and len(split_map) != len(splits):
            raise GscError("a split name is given twice")

    def report(task: str, seed: int, path: Path, outcome: Any) -> None:
        state = "kept (matches manifest)" if outcome is None else ("ok" if outcome.success else "TASK FAILED")
        click.echo(f"  {task} seed {seed}: {path} {state}")

    manifest = build_dataset(out, list(tasks), list(seeds), force=force, on_episode=report,
                             progress=_Progress("recording"), jobs=jobs, joint_sensor=profile,
                             splits={k: list(v) for k, v in split_map.items()} if split_map else None,
                             bundled=list(bundled) if bundled is not None else None, executor=where)
    failed = [e["file"] for e in manifest["episodes"] if not e.get("success", True)]
    click.echo(f"wrote {out / 'manifest.json'} ({len(manifest['episodes'])} episodes)")
    if failed:
        _fail(f"these episodes did not succeed at their task: {', '.join(failed)}")


@dataset.command("bundle")
@click.argument("source", type=click.Path(file_okay=False, exists=True, path_type=Path), default=DEFAULT_DATASET)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("datasets/bundled"),
              show_default=True, help="Directory of the bundled part's manifest.")
@handle_errors
def dataset_bundle(source: Path, out: Path) -> None:
    """Write a manifest of SOURCE's bundled episodes (files named relative to --out): the bundled part as a
    dataset of its own, without copies."""
    from gsc_replay.logs.dataset import write_bundled_manifest

    click.echo(f"wrote {write_bundled_manifest(source, out)}")


@dataset.command("complete")
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET)
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Episodes recorded in parallel processes [default: the number of CPUs, at most the episodes].")
@handle_errors
def dataset_complete(directory: Path, jobs: int | None) -> None:
    """Record the episodes of DIRECTORY's manifest that are not bundled with it, and check their sha256."""
    _complete(directory, jobs)


def _complete_if_needed(directory: Path) -> None:
    """Record a dataset's unbundled episodes before a command reads it (nothing when all are there)."""
    from gsc_replay.logs.dataset import load_manifest

    if not directory.is_dir() or not (directory / "manifest.json").is_file():
        return  # the command's own checks name the problem
    missing = [e for e in load_manifest(directory)["episodes"] if not (directory / e["file"]).exists()]
    if missing:
        click.echo(f"{directory}: {len(missing)} episodes are not bundled; recording them "
                   f"(once; `gsc-replay dataset complete` does the same)", err=True)
        _complete(directory)


def _complete(directory: Path, jobs: int | None = None) -> None:
    try:
        from gsc_replay.recorders.build import complete_dataset
    except ImportError as exc:
        raise GscError(f"{directory}: recording its unbundled episodes needs the recorder ({exc.name} is not "
                       "installed: pip install -e '.[sim]'), or record them elsewhere and copy them in") from None

    def report(task: str, seed: int, path: Path, outcome: Any) -> None:
        click.echo(f"  recorded {task} seed {seed}: {path}", err=True)

    done = complete_dataset(directory, jobs=jobs, on_episode=report)
    if done:
        click.echo(f"{directory}: recorded {len(done)} episodes, each matching the manifest", err=True)


@dataset.command("verify")
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATASET)
@click.option("--manifest", "manifest", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Check against this manifest file (any name) instead of DIRECTORY's own manifest.json.")
@click.option("--against", type=click.Path(file_okay=False, exists=True, path_type=Path), default=None,
              help="Copies that match the manifest, to say where a differing file differs [default: the "
                   "manifest's directory].")
@handle_errors
def dataset_verify(directory: Path, manifest: Path | None, against: Path | None) -> None:
    """Check every file of DIRECTORY against the sha256 in its manifest (or another one); for a file that
    differs, where it first differs from a matching copy and whether that looks like floating-point drift
    (another CPU or numeric stack) or damage."""
    from gsc_replay.logs.dataset import verify_dataset

    results = verify_dataset(directory, manifest, against)
    for r in results:
        click.echo(f"  {'ok ' if r['ok'] else 'BAD'} {r['file']} {r['why']}")
    bad = [r["file"] for r in results if not r["ok"]]
    if bad:
        _fail(f"{len(bad)} of {len(results)} files do not match the manifest")
    click.echo(f"all {len(results)} files match {manifest or directory / 'manifest.json'}")


HELP_ONLY = ("-h", "--help", "--version")
"""Arguments that make the command print its help or version and compute nothing."""


def entry() -> None:
    """The console script: starts itself again under the portable numerics' switches when it was not started
    under them (:func:`gsc_replay.numerics.reexec_if_needed`), then runs :func:`main`. A command that only
    prints its help or version computes nothing and is not started again."""
    from gsc_replay import numerics

    if sys.argv[1:] and not any(a in HELP_ONLY for a in sys.argv[1:]):
        numerics.reexec_if_needed()
    main()
