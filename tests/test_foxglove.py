"""Foxglove: the shipped layout, and ``gsc-replay serve`` through the Foxglove WebSocket protocol (a real
``websockets`` client), its pacing, warnings and bad input.

The protocol is the one specified as ``foxglove.websocket.v1``; foxglove-sdk (0.30.3 here; foxglove_bridge 3.x alike)
negotiates it under its new name ``foxglove.sdk.v1`` only. ``serve`` puts a relay in front of the SDK that renames
the old name in the handshake, so the stream is tested with a client that offers only the old name (as older
Foxglove apps, Lichtblick releases and roslibjs-foxglove do) and with one that offers only the new name, and the
handshake with every offer: each client must see a name it offered."""

from __future__ import annotations

import asyncio
import json
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from gsc_replay.cli import main
from gsc_replay.env import VARIANTS, ReplayConfig
from gsc_replay.errors import GscError
from gsc_replay.logs import cdr
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.replay import replay
from gsc_replay.study import ws_relay
from gsc_replay.study.foxglove_layout import build_layout, shipped_layout
from gsc_replay.study.live import package_asset, serve_replay

websockets = pytest.importorskip("websockets")

LOG = Path(__file__).resolve().parents[1] / "datasets/default/push_pull_seed0.mcap"
N = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _layout_topics(node) -> set[str]:
    """Every topic a layout names (message paths ``/topic.field`` and topic settings)."""
    out = set()
    if isinstance(node, dict):
        for k, v in node.items():
            if k in ("value", "topic") and isinstance(v, str) and v.startswith("/"):
                out.add(v.split(".")[0])
            elif k == "topics" and isinstance(v, dict):
                out |= set(v)
            out |= _layout_topics(v)
    elif isinstance(node, list):
        for v in node:
            out |= _layout_topics(v)
    return out


def test_shipped_layout_is_the_builders_and_names_real_topics(tmp_path):
    shipped = json.loads(shipped_layout())
    assert shipped == json.loads(build_layout(VARIANTS))
    res = CliRunner().invoke(main, ["foxglove-layout"])
    assert res.exit_code == 0 and json.loads(res.output) == shipped
    out = tmp_path / "r.mcap"
    res = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--threads", "1", "--max-slots", "30",
                                    "--mcap-out", str(out)])
    assert res.exit_code == 0, res.output
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    in_file = {c.topic for c in summary.channels.values()}
    named = _layout_topics(shipped)
    assert named <= in_file, named - in_file
    assert {"/twin/fs/error/angle", "/twin/wireless/sent/bytes", "/twin/fs/phase", T.TOPIC_PHASE} <= named
    # one /robot_description, four URDF layers: the physical arm unprefixed, each twin with its frame prefix
    urdfs = [v for v in shipped["content"]["items"][0]["content"]["config"]["layers"].values()
             if v.get("layerId") == "foxglove.Urdf"]
    assert {u["topic"] for u in urdfs} == {T.TOPIC_ROBOT_DESCRIPTION}
    assert sorted(u.get("framePrefix", "") for u in urdfs) == ["", "fs/", "wired/", "wireless/"]
    res = CliRunner().invoke(main, ["foxglove-layout", "--variant", "wired,fs_periodic@4"])
    assert res.exit_code == 0 and "/twin/fs_periodic_4/error/angle.data" in res.output


OLD_NAME, NEW_NAME = "foxglove.websocket.v1", "foxglove.sdk.v1"


async def _client(port: int, topics: list[str], seen: dict, offer: list[str]) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, subprotocols=offer) as ws:
        seen["subprotocol"] = ws.subprotocol
        channels: dict[str, dict] = {}
        while not set(topics) <= set(channels):
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            seen["ops"].append(msg["op"])
            if msg["op"] == "serverInfo":
                seen["server"] = msg
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        seen["channels"] = channels
        subs = [{"id": k + 1, "channelId": channels[t]["id"]} for k, t in enumerate(topics)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        try:
            while True:
                data = await asyncio.wait_for(ws.recv(), 10)
                if isinstance(data, bytes) and data[0] == 1:  # MessageData: sub id u32, log time u64, payload
                    sub, t = struct.unpack_from("<IQ", data, 1)
                    seen["data"][topics[sub - 1]].append((t, data[13:]))
        except websockets.ConnectionClosed:
            return


@pytest.mark.parametrize("offer", [[OLD_NAME], [NEW_NAME]], ids=["old-name-only", "new-name-only"])
def test_serve_streams_the_log_and_the_twins(offer):
    ready: queue.Queue[int] = queue.Queue()
    result: dict = {}

    def run() -> None:
        result["stats"] = serve_replay(LOG, ["wired", "wireless", "fs"], 0, ReplayConfig(threads=1), port=0,
                                       max_slots=N, speed=1.0, rate_hz=100, on_ready=ready.put)

    server = threading.Thread(target=run, daemon=True)
    server.start()
    port = ready.get(timeout=30)
    topics = [T.TOPIC_JOINT_STATES, T.twin_topic("wired", T.TWIN_JOINT_STATES),
              T.twin_topic("fs", T.TWIN_ERROR_ANGLE), T.TOPIC_ROBOT_DESCRIPTION]
    seen: dict = {"ops": [], "data": defaultdict(list)}

    asyncio.run(_client(port, topics, seen, offer))
    server.join(30)
    assert not server.is_alive()
    assert seen["subprotocol"] == offer[0]  # the name the client offered, whichever
    assert seen["ops"][0] == "serverInfo" and "advertise" in seen["ops"]
    assert seen["server"]["name"] == "gsc-replay"
    ch = seen["channels"][T.twin_topic("wired", T.TWIN_JOINT_STATES)]
    assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == ("cdr", T.JOINT_STATE, "ros2msg")
    assert seen["channels"][T.TOPIC_JOINT_STATES]["schemaName"] == T.JOINT_STATE

    traj = load_trajectory(LOG).head(N)
    t0 = int(traj.t_ns[0])
    index = R.read_index(LOG)
    logged = R.read_topic(index, T.TOPIC_JOINT_STATES)
    by_time = {int(t): logged.payload(i) for i, t in enumerate(logged.log_time_ns.tolist())}
    phys = seen["data"][T.TOPIC_JOINT_STATES]
    assert len(phys) >= 20  # 300 slots at 100 Hz: up to 30, a few of the log's samples are missing
    for t, payload in phys:
        assert (t - t0) % 10_000_000 == 0 and payload == by_time[t]  # the log's own message, every 10th slot
        js = cdr.decode_joint_state(payload)
        np.testing.assert_array_equal(js["position"][:7], traj.q[(t - t0) // 1_000_000])

    wired_q: list[np.ndarray] = []
    err: list[float] = []
    rows: list = []
    res = replay(traj, ["wired", "wireless", "fs"], [0], ReplayConfig(threads=1), trace=True, on_start=rows.extend,
                 on_slot=lambda r, st: wired_q.append(st.q[0]))
    err = res["trace"]["e_q"][[r.variant for r in rows].index("fs")]
    twin = seen["data"][T.twin_topic("wired", T.TWIN_JOINT_STATES)]
    # every 10th slot from the first; a full test suite's CI run received 28 of the 30 (the last messages before
    # the server closes can miss a client that is slow at that moment): at most 2 missing, every one received right
    assert N // 10 - 2 <= len(twin) <= N // 10 and twin[0][0] == t0
    for t, payload in twin:
        js = cdr.decode_joint_state(payload)
        slot = (t - t0) // 1_000_000
        assert js["stamp_ns"] == t
        np.testing.assert_array_equal(js["position"][:7], wired_q[slot])
    fs_err = seen["data"][T.twin_topic("fs", T.TWIN_ERROR_ANGLE)]
    assert N // 10 - 2 <= len(fs_err) <= N // 10
    for t, payload in fs_err:
        assert struct.unpack_from("<d", payload, 4)[0] == err[(t - t0) // 1_000_000]
    assert any(b"<robot" in p for _, p in seen["data"][T.TOPIC_ROBOT_DESCRIPTION])
    stats = result["stats"]
    assert stats["slots"] == N
    assert stats["speed"] < 1.1  # paced to the log's clock, not as fast as it can


def test_handshake_names_what_the_client_offered():
    """Every offer of the protocol is served under a name the client offered; a client that offers no
    subprotocol is refused, as the SDK refuses it; a client that leaves within its request or sends no HTTP
    does not disturb the server; serve leaves no relay thread behind."""
    ready: queue.Queue[int] = queue.Queue()
    stop = threading.Event()
    result: dict = {}

    def run() -> None:
        result["stats"] = serve_replay(LOG, ["wired"], 0, ReplayConfig(threads=1), port=0, max_slots=20,
                                       on_ready=ready.put, stop=stop)

    server = threading.Thread(target=run, daemon=True)
    server.start()
    port = ready.get(timeout=30)

    async def agreed(offer: list[str] | None) -> str:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=offer) as ws:
                first = json.loads(await asyncio.wait_for(ws.recv(), 10))
                assert first["op"] == "serverInfo"
                return str(ws.subprotocol)
        except websockets.InvalidStatus as exc:
            return str(exc.response.status_code)

    try:
        with socket.create_connection(("127.0.0.1", port)) as s:  # gone before its request ends
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
        with socket.create_connection(("127.0.0.1", port)) as s:  # no HTTP at all
            s.sendall(b"\x00" * 100)
        assert asyncio.run(agreed([OLD_NAME])) == OLD_NAME
        assert asyncio.run(agreed([NEW_NAME])) == NEW_NAME
        assert asyncio.run(agreed([OLD_NAME, NEW_NAME])) == NEW_NAME
        assert asyncio.run(agreed([NEW_NAME, OLD_NAME])) == NEW_NAME
        assert asyncio.run(agreed(["x.other", OLD_NAME])) == OLD_NAME
        assert asyncio.run(agreed(None)) == "400"
    finally:
        stop.set()
        server.join(30)
    assert not server.is_alive() and result["stats"]["slots"] == 0
    assert not [t for t in threading.enumerate() if t.name == "foxglove-relay"]


def test_offer_rewrite():
    head = (b"GET / HTTP/1.1\r\nHost: x\r\nsec-websocket-protocol: a\r\nUpgrade: websocket\r\n"
            b"Sec-WebSocket-Protocol: foxglove.websocket.v1 , b\r\n\r\n")
    out, renamed = ws_relay.rewrite_offer(head)
    assert renamed
    assert out == (b"GET / HTTP/1.1\r\nHost: x\r\nSec-WebSocket-Protocol: a, foxglove.websocket.v1, b, "
                   b"foxglove.sdk.v1\r\nUpgrade: websocket\r\n\r\n")
    both = b"GET / HTTP/1.1\r\nSec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n\r\n"
    assert ws_relay.rewrite_offer(both) == (both, False)
    assert ws_relay.rewrite_offer(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")[1] is False
    answer = b"HTTP/1.1 101 Switching Protocols\r\nsec-websocket-protocol: foxglove.sdk.v1\r\n\r\n"
    assert ws_relay.rewrite_answer(answer) == (
        b"HTTP/1.1 101 Switching Protocols\r\nsec-websocket-protocol: foxglove.websocket.v1\r\n\r\n")
    refused = b"HTTP/1.1 400 Bad Request\r\nsec-websocket-protocol: foxglove.sdk.v1\r\n\r\n"
    assert ws_relay.rewrite_answer(refused) == refused


def test_serve_warns_when_the_machine_cannot_keep_up():
    warnings: list[str] = []
    stats = serve_replay(LOG, ["wired", "wireless"], 0, ReplayConfig(threads=1), port=0, max_slots=1200,
                         speed=500.0, warn=warnings.append, wait_for_client=False)
    assert stats["slots"] == 1200 and stats["speed"] < 500
    assert len(warnings) == 1 and "below --speed 500" in warnings[0] and "x real time" in warnings[0]


def test_port_in_use_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(GscError, match=f"port {port} on 127.0.0.1 is in use"):
            serve_replay(LOG, ["wired"], 0, ReplayConfig(threads=1), port=port, max_slots=20)
        res = CliRunner().invoke(main, ["serve", str(LOG), "--variant", "wired", "--port", str(port),
                                        "--max-slots", "20"])
    assert res.exit_code == 1
    assert res.output.strip().splitlines()[-1] == f"error: port {port} on 127.0.0.1 is in use; give another with --port"


def test_ctrl_c_stops_cleanly():
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", "serve", str(LOG),
                             "--variant", "wired", "--port", str(port)], stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline() if proc.stderr else ""
        assert f"serving ws://127.0.0.1:{port}" in line
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err  # what serve said, when it did not stop cleanly
    assert err.strip() == "stopped"


def test_a_signal_during_serve_sets_the_stop_flag_and_raises_nothing():
    """serve's Ctrl-C and SIGTERM only set the stream's stop flag (so no KeyboardInterrupt can land inside a lock's
    release in the main thread's waits, which surfaced as 'RuntimeError: release unlocked lock' with a traceback);
    a second signal raises KeyboardInterrupt; the handlers before are restored afterwards."""
    import os  # noqa: PLC0415 - this test alone signals its own process

    from gsc_replay.cli import _stop_on_signals  # noqa: PLC0415 - serve's helper

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    restore = _stop_on_signals(stop)
    try:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 5
        while not stop.is_set() and time.monotonic() < deadline:
            threading.Event().wait(0.01)  # the wait serve's loop makes: the signal arrives during it
        assert stop.is_set()

        def second_signal() -> None:
            os.kill(os.getpid(), signal.SIGTERM)
            threading.Event().wait(1)

        with pytest.raises(KeyboardInterrupt):
            second_signal()
    finally:
        restore()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_package_assets():
    assert package_asset("package://example-robot-data/robots/panda_description/urdf/panda.urdf")[:5] == b"<?xml"
    assert package_asset("package://example-robot-data/../../../etc/passwd") is None
    assert package_asset("file:///etc/passwd") is None
