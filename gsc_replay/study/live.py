"""``gsc-replay serve``: a replay streamed live through the Foxglove WebSocket protocol (the official foxglove-sdk).

The replay runs as ``replay --mcap-out`` runs it (:func:`gsc_replay.replay.replay` with a
:class:`~gsc_replay.study.replay_mcap.TwinRecorder`), and every block of slots is published, paced to the
log's clock times ``1 / speed``, as the messages a replay file holds (the log's topics and each twin's): a
Foxglove app connected to ``ws://HOST:PORT`` with the shipped layout watches the twins move. Streaming starts
when the first client subscribes. Latched topics (``/robot_description``, ``/tf_static``) are published again
when a client subscribes to one for the first time (a client that subscribes again gets nothing more: re-sent to
every subscriber, a re-subscribing client would fill the others' queues). Mesh URIs
``package://example-robot-data/...`` of the URDF are served through the protocol's asset fetch.

Clients offering the protocol under either name, ``foxglove.sdk.v1`` or the old ``foxglove.websocket.v1``, are
served: the SDK's server (which knows only the new name) listens on an ephemeral port of 127.0.0.1 behind a
small relay on ``HOST:PORT`` that renames the old name in the WebSocket handshake
(:mod:`gsc_replay.study.ws_relay`), which also disconnects a client that leaves more than
:data:`~gsc_replay.study.ws_relay.CLIENT_BUFFER` bytes of its stream unread: a stalled client costs a bounded
amount of memory and cannot hold up the server's stop, which takes at most a few seconds whatever the clients do.

This module never writes a file; it raises :class:`~gsc_replay.errors.GscError` for what the user can fix.
"""

from __future__ import annotations

import contextlib
import errno
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from gsc_replay import robot
from gsc_replay.config import SLOT_NS
from gsc_replay.env import VARIANTS, ReplayConfig, RowSpec, TemporalPolicy
from gsc_replay.errors import GscError
from gsc_replay.logs import cdr
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import TopicMap, Trajectory, load_trajectory
from gsc_replay.logs.writer import ros2msg_definition
from gsc_replay.replay import replay
from gsc_replay.sim.twin import object_from_metadata
from gsc_replay.study import replay_mcap as RM
from gsc_replay.study.ws_relay import Relay

BLOCK_SLOTS = 20
"""Slots replayed between two publications (20 ms of log time): the stream's added latency."""
LAG_WARN_S = 0.25
"""Warn once the stream is this far behind the log's clock (after at least one second of log time)."""


BACKLOG = 4096
"""Outgoing messages the SDK buffers per connection (it drops the oldest beyond). The relay reads every connection
as fast as the SDK writes, so this holds only a burst (a 20-slot block of every topic at 1 kHz is under 1000
messages); a slow client's backlog waits in the relay, bounded in bytes (see :mod:`gsc_replay.study.ws_relay`)."""
SERVED_CLIENTS = 4096
"""Clients remembered as having received the latched topics (the oldest are forgotten: one more latched send)."""
STOP_WAIT_S = 1.0
"""Time the SDK's server gets to stop by itself before the relay cuts the connections it may be waiting for."""


class _Stopped(Exception):
    """Raised from inside the replay's callback to end it when ``stop`` is set."""


class _Listener:
    """The foxglove-sdk server listener: whether a client subscribed, and which latched topics a client subscribed
    to that it has not been sent yet.

    Args:
        latched: the latched topics.
    """

    def __init__(self, latched: Collection[str]) -> None:
        self.lock = threading.Lock()
        self.subscribed = threading.Event()
        self.latched = frozenset(latched)
        self.waiting: dict[str, set[int]] = {}
        """Latched topic -> clients subscribed to it that have not been sent it."""
        self.served: OrderedDict[int, set[str]] = OrderedDict()
        """Client id -> the latched topics it has been sent (the :data:`SERVED_CLIENTS` most recent clients)."""
        self.count = 0

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.lock:
            self.count += 1
            topic = channel.topic
            if topic in self.latched and topic not in self.served.get(client.id, ()):
                self.waiting.setdefault(topic, set()).add(client.id)
        self.subscribed.set()

    def settle(self, quiet_s: float = 0.5, limit_s: float = 3.0) -> None:
        """Wait until no subscription has arrived for ``quiet_s`` (at most ``limit_s``): a client subscribes to
        its topics one after another, and a stream that starts on the first would miss the others' first
        messages."""
        end = time.monotonic() + limit_s
        seen = self.count
        while time.monotonic() < end:
            time.sleep(quiet_s)
            with self.lock:
                now = self.count
            if now == seen:
                return
            seen = now

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self.lock:
            self.waiting.get(channel.topic, set()).discard(client.id)

    def take_new(self) -> set[str]:
        """The latched topics to publish now (a client waits for each), its clients marked as served."""
        with self.lock:
            waiting, self.waiting = self.waiting, {}
            new = set()
            for topic, clients in waiting.items():
                for c in clients:
                    self.served.setdefault(c, set()).add(topic)
                    self.served.move_to_end(c)
                new |= {topic} if clients else set()
            while len(self.served) > SERVED_CLIENTS:
                self.served.popitem(last=False)
        return new


def package_asset(uri: str) -> bytes | None:
    """The bytes of a ``package://example-robot-data/...`` URI (the URDF's meshes), None for anything else."""
    if not uri.startswith(robot.PACKAGE_PREFIX):
        return None
    root = robot.share_dir().resolve()
    path = (root / uri[len(robot.PACKAGE_PREFIX):]).resolve()
    if root not in path.parents or not path.is_file():
        return None
    return path.read_bytes()


class _Stream:
    """One replay's publication through the SDK's server: the latched topics when clients ask for them, and every
    block of slots the recorder hands over, paced to the log's clock ``1 / speed``.

    Args:
        channels: topic -> the SDK's channel.
        latched: latched topic -> its payloads.
        physical: the log's per-slot topics as ``(topic, log_time_ns, payloads)``, thinned to the publication rate.
        port: the relay's port (reported in :attr:`stats`).
    """

    def __init__(self, channels: dict[str, Any], latched: dict[str, list[bytes]],
                 physical: list[tuple[str, np.ndarray, list[bytes]]], scene: RM.TwinScene, listener: _Listener,
                 server: Any, *, t0: int, decim: int, speed: float, n_variants: int, port: int, n_slots: int,
                 seed: int, stop: threading.Event | None, warn: Callable[[str], object]) -> None:
        self.channels = channels
        self.latched = latched
        self.physical = physical
        self.cursor = [0] * len(physical)
        self.scene = scene
        self.listener = listener
        self.server = server
        self.t0 = t0
        self.decim = decim
        self.speed = speed
        self.n_variants = n_variants
        self.stop = stop
        self.warn = warn
        self.stats: dict[str, Any] = {"port": port, "messages": 0, "slots": 0}
        self.warned = False
        self.clock: dict[str, float] = {}
        self.rec = RM.TwinRecorder(n_slots, seed, BLOCK_SLOTS, self.on_block)

    def publish_latched(self, topics: set[str] | None = None) -> None:
        """Publish the latched topics (those of ``topics`` only, if given) at the log's first time."""
        for topic, payloads in self.latched.items():
            if topics is None or topic in topics:
                for p in payloads:
                    self.channels[topic].log(p, log_time=self.t0)
                    self.stats["messages"] += 1

    def on_start(self, rows: list[RowSpec]) -> None:
        """The replay's ``on_start``: tells the recorder the replay's rows and starts the stream's wall clock."""
        self.rec.on_start(rows)
        self.clock["wall0"] = time.perf_counter()

    def on_block(self, blocks: dict[str, RM.TwinBlock]) -> None:
        """The recorder's ``on_block``: publishes the block's messages once the paced clock reaches its last slot."""
        if self.stop is not None and self.stop.is_set():
            raise _Stopped
        first = next(iter(blocks.values()))
        s_hi = int(first.slots[-1])
        t_hi = int(self.scene.t_ns[s_hi])
        out = self._messages(blocks, t_hi)
        self._pace((t_hi - self.t0) / 1e9)
        new = self.listener.take_new()
        if new:
            self.publish_latched(new)
        for tt, topic, p in out:
            self.channels[topic].log(p, log_time=tt)
        self.stats["messages"] += len(out)
        self.stats["slots"] = s_hi + 1
        self.server.broadcast_time(t_hi)

    def _messages(self, blocks: dict[str, RM.TwinBlock], t_hi: int) -> list[tuple[int, str, bytes]]:
        """The log's unsent messages up to ``t_hi`` and the twins' of ``blocks``, as ``(t, topic, payload)`` by time."""
        out: list[tuple[int, str, bytes]] = []
        for k, (topic, t, payloads) in enumerate(self.physical):
            c = self.cursor[k]
            j = int(np.searchsorted(t, t_hi, side="right"))
            out.extend(zip(t[c:j].tolist(), [topic] * (j - c), payloads[c:j], strict=True))
            self.cursor[k] = j
        for block in blocks.values():
            for topic, (t, payloads, _) in RM.encode_twin(block, self.scene).items():
                slots = (t - self.t0) // SLOT_NS
                for tt, p, s in zip(t.tolist(), payloads, slots.tolist(), strict=True):
                    if topic == T.TOPIC_TF or s % self.decim == 0:
                        out.append((tt, topic, p))
        out.sort(key=lambda m: m[0])
        return out

    def _pace(self, log_s: float) -> None:
        """Wait until ``log_s`` of log time is due at ``speed``; warn once when the stream runs late."""
        target = self.clock["wall0"] + log_s / self.speed
        now = time.perf_counter()
        if now < target:
            if self.stop is None:
                time.sleep(target - now)
            elif self.stop.wait(target - now):  # a slow --speed paces long waits: Ctrl-C ends them
                raise _Stopped
        elif not self.warned and log_s >= 1.0 and now - target > LAG_WARN_S:
            achieved = log_s / (now - self.clock["wall0"])
            self.warn(f"this machine replays {self.n_variants} twins of this log at about {achieved:.2f}x real "
                      f"time, below --speed {self.speed:g}; the stream runs late (ask for --speed "
                      f"{achieved * 0.9:.2f} or less, or fewer variants)")
            self.warned = True

    def result(self) -> dict[str, Any]:
        """The stream's figures once the replay has ended (see :func:`serve_replay`)."""
        wall = time.perf_counter() - self.clock.get("wall0", time.perf_counter())
        log_s = self.stats["slots"] * SLOT_NS / 1e9
        return {**self.stats, "log_s": log_s, "wall_s": wall, "speed": log_s / wall if wall > 0 else float("inf")}


def serve_replay(log: str | Path, variants: Sequence[str] | None, seed: int, cfg: ReplayConfig, *,
                 speed: float = 1.0, host: str = "127.0.0.1", port: int = 8765, max_slots: int | None = None,
                 rate_hz: float = 100.0, joint_topic: str | None = None,
                 policies: dict[str, TemporalPolicy] | None = None,
                 on_ready: Callable[[int], object] | None = None, warn: Callable[[str], object] = lambda m: None,
                 stop: threading.Event | None = None, wait_for_client: bool = True) -> dict[str, Any]:
    """Serve one replay of ``log`` live (see the module docstring); returns once it has been streamed.

    Args:
        variants: the twins to stream (None: Wired, Wireless and FS where the log allows FS).
        seed: the channel seed of every twin.
        speed: log seconds per wall second.
        port: TCP port (0: any free port; ``on_ready`` is told which).
        rate_hz: publication rate of the per-slot topics (the log is 1 kHz; 100 Hz keeps a browser fluent).
        on_ready: called with the port once the server listens, before waiting for a client.
        warn: called with a one-line warning when the machine cannot keep up with ``speed`` and when the log
            has topics whose types have no standard ROS 2 form (left out).
        stop: set it to end the stream early (as Ctrl-C does).
        wait_for_client: start when the first client subscribes (False: at once).

    Returns:
        ``slots``, ``log_s``, ``wall_s``, ``speed`` (achieved), ``messages`` (published), ``port``.

    Raises:
        GscError: the port cannot be bound, the log cannot be read, a variant is unknown.
    """
    import foxglove  # noqa: PLC0415 - optional (the viz extra); only serve needs it

    if not speed > 0:
        raise GscError(f"--speed must be > 0, got {speed}")
    policies = dict(policies or {})
    traj, variants, log_topics = _load_log(log, variants, joint_topic, max_slots, warn)
    obj = object_from_metadata(traj.metadata if not traj.missing_for_fs() else {})
    have_obj = obj.kind != "none" and traj.object_position is not None and cfg.twin.object_model
    scene = RM.TwinScene.of(traj, have_obj)
    t0 = int(traj.t_ns[0])
    decim = max(1, round(1000.0 / float(rate_hz)))

    ctx = foxglove.Context()
    channels: dict[str, Any] = {}
    for topic, msgtype in _channel_types(log_topics, variants, policies, have_obj):
        channels[topic] = foxglove.Channel(topic, message_encoding="cdr", context=ctx, schema=foxglove.Schema(
            name=msgtype, encoding="ros2msg", data=ros2msg_definition(msgtype)))
    latched = _latched_payloads(log_topics, variants, t0)
    physical = _physical_streams(log_topics, t0, decim)
    listener = _Listener(latched)
    # The SDK listens on loopback only; clients reach it through the relay on the user's address, which also
    # admits those that offer only the protocol's old name (see gsc_replay.study.ws_relay).
    try:
        server = foxglove.start_server(name="gsc-replay", host="127.0.0.1", port=0,
                                       server_listener=cast(Any, listener), context=ctx,
                                       capabilities=[foxglove.Capability.Time], asset_handler=package_asset,
                                       message_backlog_size=BACKLOG)
    except RuntimeError as exc:
        raise GscError(f"the Foxglove server cannot start on 127.0.0.1 ({exc})") from None
    relay = _start_relay(server, host, port)
    stream = _Stream(channels, latched, physical, scene, listener, server, t0=t0, decim=decim, speed=speed,
                     n_variants=len(variants), port=relay.port, n_slots=traj.n_slots, seed=seed, stop=stop,
                     warn=warn)
    try:
        if on_ready is not None:
            on_ready(relay.port)
        while wait_for_client and not listener.subscribed.wait(0.1):
            if stop is not None and stop.is_set():
                return {**stream.stats, "log_s": 0.0, "wall_s": 0.0, "speed": 0.0}
        if wait_for_client:
            listener.settle()  # a client subscribes to its topics one after another: let the rest arrive
        listener.take_new()
        stream.publish_latched()
        with contextlib.suppress(_Stopped):
            replay(traj, variants, [seed], cfg, policies=policies, on_start=stream.on_start,
                   on_slot=stream.rec.on_slot)
        return stream.result()
    finally:
        _shut_down(server, relay)


def _load_log(log: str | Path, variants: Sequence[str] | None, joint_topic: str | None, max_slots: int | None,
              warn: Callable[[str], object]) -> tuple[Trajectory, list[str], dict[str, RM.LogTopic]]:
    """The log's trajectory, the variants to stream and the log's topics (``warn`` told of those left out)."""
    traj = load_trajectory(log, TopicMap(joints=joint_topic)).head(max_slots)
    if variants is None:
        variants = [v for v in VARIANTS if v != "fs" or not traj.missing_for_fs()]
    variants = list(variants)
    log_topics, _, skipped = RM.read_log_topics(log, int(traj.t_ns[-1]))
    if skipped:
        warn(RM.skipped_note(skipped))
    return traj, variants, log_topics


def _channel_types(log_topics: dict[str, RM.LogTopic], variants: Sequence[str], policies: Collection[str],
                   have_obj: bool) -> list[tuple[str, str]]:
    """The channels to open, in order, as ``(topic, msgtype)``: the log's, the standard ones it lacks, the twins'."""
    out = [(lt.topic, lt.msgtype) for lt in log_topics.values()]
    for topic, msgtype in ((T.TOPIC_TF, T.TF_MESSAGE), (T.TOPIC_TF_STATIC, T.TF_MESSAGE),
                           (T.TOPIC_ROBOT_DESCRIPTION, T.STRING)):
        if topic not in {t for t, _ in out}:
            out.append((topic, msgtype))
    for v in variants:
        runs_fs = v == "fs" or v in policies
        for suffix, msgtype in T.TWIN_TOPIC_TYPES.items():
            if suffix in (T.TWIN_OBJECT_POSE, T.TWIN_ERROR_OBJECT) and not have_obj:
                continue
            if suffix == T.TWIN_FS_PHASE and not runs_fs:
                continue
            out.append((T.twin_topic(RM.variant_slug(v), suffix), msgtype))
    return out


def _latched_payloads(log_topics: dict[str, RM.LogTopic], variants: Sequence[str], t0: int) -> dict[str, list[bytes]]:
    """Latched topic -> the payloads published to each client that subscribes to it."""
    # the log's first /robot_description only (replay reads that one; a log may repeat a large URDF thousands of
    # times, every copy sent to every new subscriber), every /tf_static (each can hold other frames)
    latched: dict[str, list[bytes]] = {
        lt.topic: list(lt.payloads[:1] if lt.topic == T.TOPIC_ROBOT_DESCRIPTION else lt.payloads)
        for lt in log_topics.values() if lt.latched}
    latched.setdefault(T.TOPIC_ROBOT_DESCRIPTION, [cdr.encode_string(robot.urdf_text())])
    latched.setdefault(T.TOPIC_TF_STATIC, []).append(RM.twin_static_tf(variants, t0))
    return latched


def _physical_streams(log_topics: dict[str, RM.LogTopic], t0: int,
                      decim: int) -> list[tuple[str, np.ndarray, list[bytes]]]:
    """The log's per-slot topics as ``(topic, log_time_ns, payloads)``, thinned to the publication rate."""
    physical = []
    for lt in log_topics.values():
        if lt.latched:
            continue
        t = lt.log_time_ns  # /tf is 100 Hz already: kept whole
        keep = np.ones(len(t), bool) if lt.topic == T.TOPIC_TF else ((t - t0) // SLOT_NS) % decim == 0
        idx = np.flatnonzero(keep)
        physical.append((lt.topic, t[idx], [lt.payloads[i] for i in idx.tolist()]))
    return physical


def _start_relay(server: Any, host: str, port: int) -> Relay:
    """The relay listening on ``host:port`` to the SDK's ``server`` (stopped if the port cannot be bound)."""
    try:
        return Relay(host, port, server.port)
    except OSError as exc:
        server.stop()
        why = "is in use" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror or exc})"
        raise GscError(f"port {port} on {host} {why}; give another with --port") from None


def _shut_down(server: Any, relay: Relay) -> None:
    """Stop the SDK's server, then the relay, in a bounded time whatever the clients do.

    The server first: the relay then forwards what the SDK sent last and sees each connection close. The SDK's
    ``stop`` waits until it has handed every connection what it holds for it, and cannot be interrupted (no
    signal handler runs in this thread meanwhile), so it runs in a thread of its own; the relay reads every
    connection as fast as the SDK writes, but should the SDK still wait after :data:`STOP_WAIT_S`, closing the
    relay cuts the connections it waits for, and its thread is left to end by itself.
    """
    stopper = threading.Thread(target=server.stop, name="foxglove-stop", daemon=True)
    stopper.start()
    try:
        stopper.join(STOP_WAIT_S)
    finally:
        relay.close()
    stopper.join(STOP_WAIT_S)
