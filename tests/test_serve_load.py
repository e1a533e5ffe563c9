"""``gsc-replay serve`` under load: stalled clients (they subscribe and never read), clients that subscribe and
unsubscribe over and over, and well-behaved ones, 50 in all on 127.0.0.1.

The server must keep its memory bounded (the relay cuts a client that leaves too much unread; a latched topic is
sent once per client, not again on every re-subscription), keep streaming to the well-behaved clients, and stop
on SIGTERM within a few seconds with serve's one line and exit status. Every loop here is bounded in count and
time; the serve process is killed should it outlive the test."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest

from gsc_replay.logs import topics as T
from gsc_replay.study import live, ws_relay

websockets = pytest.importorskip("websockets")

LOG = Path(__file__).resolve().parents[1] / "datasets/default/push_pull_seed0.mcap"
SUBPROTOCOL = "foxglove.websocket.v1"
N_STALLED, N_RESUBSCRIBING, N_GOOD = 20, 20, 10
LOAD_S = 15.0
"""Long enough for the stalled clients' socket buffers to fill (after which an unbounded server grows)."""
STOP_S = 6.0
LATCHED = [T.TOPIC_ROBOT_DESCRIPTION, T.TOPIC_TF_STATIC]


def _status_kb(pid: int) -> dict[str, int]:
    with open(f"/proc/{pid}/status") as f:
        fields = dict(line.split(":", 1) for line in f)
    return {k: int(fields[k].split()[0]) for k in ("VmRSS", "VmHWM")}


def _masked_text(text: str) -> bytes:
    """A client's text frame (RFC 6455: client frames are masked)."""
    data = text.encode()
    mask = os.urandom(4)
    n = len(data)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n))
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data))


def _upgrade_request() -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    return (f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
            ).encode()


def _stalled(port: int, channel_ids: list[int]) -> socket.socket:
    """Connect, subscribe to every channel, and never read again (a small receive buffer, so that it fills)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(10)
    sock.connect(("127.0.0.1", port))
    sock.sendall(_upgrade_request())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)  # byte by byte: nothing beyond the HTTP head is read
    assert head.startswith(b"HTTP/1.1 101"), head
    subs = [{"id": k + 1, "channelId": c} for k, c in enumerate(channel_ids)]
    sock.sendall(_masked_text(json.dumps({"op": "subscribe", "subscriptions": subs})))
    return sock


async def _channels(ws) -> dict[str, int]:
    """Topic -> channel id, from the server's advertisements (until the latched topics and /joint_states)."""
    channels: dict[str, int] = {}
    deadline = time.monotonic() + 10
    while not {*LATCHED, T.TOPIC_JOINT_STATES} <= set(channels) and time.monotonic() < deadline:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if msg["op"] == "advertise":
            channels.update({c["topic"]: c["id"] for c in msg["channels"]})
    return channels


def _count(data, topics: dict[int, str], seen: Counter) -> None:
    if isinstance(data, bytes) and data[:1] == b"\x01":  # MessageData: subscription id u32, log time u64, payload
        seen[topics.get(struct.unpack_from("<I", data, 1)[0], "?")] += 1


async def _good(port: int, seen: Counter, until: float) -> None:
    """Subscribe once to /joint_states and the latched topics and read everything until ``until``."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, subprotocols=[SUBPROTOCOL]) as ws:
        channels = await _channels(ws)
        topics = {k + 1: t for k, t in enumerate([T.TOPIC_JOINT_STATES, *LATCHED])}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": k, "channelId": channels[t]} for k, t in topics.items()]}))
        while (left := until - time.monotonic()) > 0:
            try:
                _count(await asyncio.wait_for(ws.recv(), min(left, 1.0)), topics, seen)
            except TimeoutError:
                continue
        seen["connected at the end"] += 1


async def _resubscribing(port: int, seen: Counter, until: float, rounds: int = 1000) -> None:
    """Subscribe to the latched topics and unsubscribe again, ``rounds`` times at most, until ``until``; read
    everything meanwhile."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, subprotocols=[SUBPROTOCOL]) as ws:
        channels = await _channels(ws)
        topics: dict[int, str] = {}

        async def read() -> None:
            async for data in ws:
                _count(data, topics, seen)

        reader = asyncio.ensure_future(read())
        try:
            for k in range(rounds):
                if time.monotonic() > until:
                    break
                ids = {2 * k + 1 + j: t for j, t in enumerate(LATCHED)}
                topics.update(ids)
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i, "channelId": channels[t]} for i, t in ids.items()]}))
                await asyncio.sleep(0.03)
                await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": list(ids)}))
                await asyncio.sleep(0.01)
                seen["rounds"] += 1
        finally:
            reader.cancel()
            await asyncio.gather(reader, return_exceptions=True)


def _serving_port(err: Path, proc: subprocess.Popen, limit_s: float = 60.0) -> int:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and proc.poll() is None:
        if m := re.search(r"serving ws://127\.0\.0\.1:(\d+)", err.read_text()):
            return int(m.group(1))
        time.sleep(0.1)
    raise AssertionError(f"serve did not start: {err.read_text()}")


@pytest.mark.slow  # about 30 s: the load lasts LOAD_S
def test_serve_under_load_stays_bounded_streams_and_stops_on_sigterm(tmp_path):
    err = tmp_path / "serve.err"  # a file, not a pipe: a pipe nobody drains would stall the server itself
    # --speed 0.25: the 7 s log streams for at least 28 s, longer than the load; --rate-hz 1000: every slot, so
    # that the stalled clients' socket buffers fill within the load
    with open(err, "w") as f:
        proc = subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", "serve", str(LOG),
                                 "--variant", "wired", "--port", "0", "--speed", "0.25", "--rate-hz", "1000"],
                                stdout=subprocess.DEVNULL, stderr=f)
    try:
        port = _serving_port(err, proc)
        time.sleep(0.5)
        idle_kb = _status_kb(proc.pid)["VmRSS"]
        # the peak from here on (reading the log at the start peaks higher than the stream needs): "5" resets it
        Path(f"/proc/{proc.pid}/clear_refs").write_text("5")
        good: list[Counter] = [Counter() for _ in range(N_GOOD)]
        resub: list[Counter] = [Counter() for _ in range(N_RESUBSCRIBING)]
        samples: list[int] = []

        async def channel_ids() -> list[int]:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
                return list((await _channels(ws)).values())

        async def load() -> None:
            until = time.monotonic() + LOAD_S
            clients = [asyncio.ensure_future(_good(port, c, until)) for c in good]
            clients += [asyncio.ensure_future(_resubscribing(port, c, until)) for c in resub]
            try:
                while time.monotonic() < until:
                    await asyncio.sleep(0.5)
                    samples.append(_status_kb(proc.pid)["VmHWM"])
                await asyncio.wait_for(asyncio.gather(*clients), 30)
            finally:
                for c in clients:
                    c.cancel()
                await asyncio.gather(*clients, return_exceptions=True)

        ids = asyncio.run(channel_ids())
        stalled = [_stalled(port, ids) for _ in range(N_STALLED)]
        try:
            asyncio.run(load())
            assert proc.poll() is None, err.read_text()  # still streaming: the stop below is mid-stream
            peak_kb = _status_kb(proc.pid)["VmHWM"]
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)  # the stalled clients still connected
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(30)
            stop_s = time.monotonic() - t0
        finally:
            for sock in stalled:
                sock.close()
    finally:
        proc.kill()
        proc.wait(10)
    lines = err.read_text().strip().splitlines()
    print(f"idle RSS {idle_kb / 1024:.0f} MB, peak {peak_kb / 1024:.0f} MB, peak so far every 0.5 s (MB) "
          f"{[s // 1024 for s in samples]}; SIGTERM to exit {stop_s:.2f} s; good clients received "
          f"{[c[T.TOPIC_JOINT_STATES] for c in good]} joint states; re-subscribing clients made "
          f"{sum(c['rounds'] for c in resub)} rounds and received {[c[T.TOPIC_ROBOT_DESCRIPTION] for c in resub]} "
          f"robot descriptions")
    assert peak_kb < 2 * idle_kb + 200 * 1024
    assert stop_s < STOP_S
    # serve's lines only: no error from the SDK about a client it lost, no traceback from the relay's shutdown
    assert proc.returncode == 0, lines
    assert [line for line in lines if not line.startswith(("serving ws://", "warning: "))] == ["stopped"], lines
    for c in good:
        assert c["connected at the end"] == 1 and c[T.TOPIC_JOINT_STATES] >= 100, c
        assert 1 <= c[T.TOPIC_ROBOT_DESCRIPTION] <= N_STALLED + N_RESUBSCRIBING + N_GOOD, c
    assert sum(c["rounds"] for c in resub) >= 10 * N_RESUBSCRIBING
    # each client's first subscription sends the latched topics to every subscriber, and nothing else does
    for c in resub:
        assert c[T.TOPIC_ROBOT_DESCRIPTION] <= N_STALLED + N_RESUBSCRIBING + N_GOOD, c


def test_latched_topics_are_published_for_a_clients_first_subscription_only():
    listener = live._Listener([T.TOPIC_ROBOT_DESCRIPTION])
    rd, js = SimpleNamespace(topic=T.TOPIC_ROBOT_DESCRIPTION), SimpleNamespace(topic=T.TOPIC_JOINT_STATES)
    a, b, c = (SimpleNamespace(id=i) for i in (1, 2, 3))
    listener.on_subscribe(a, rd)
    listener.on_subscribe(a, js)
    assert listener.take_new() == {T.TOPIC_ROBOT_DESCRIPTION} and listener.subscribed.is_set()
    for _ in range(100):  # a client that re-subscribes is not sent it again
        listener.on_unsubscribe(a, rd)
        listener.on_subscribe(a, rd)
    assert listener.take_new() == set()
    listener.on_subscribe(b, rd)  # gone again before the next publication: nothing to send
    listener.on_unsubscribe(b, rd)
    assert listener.take_new() == set()
    listener.on_subscribe(b, rd)
    listener.on_subscribe(c, rd)
    assert listener.take_new() == {T.TOPIC_ROBOT_DESCRIPTION}
    assert listener.take_new() == set()


def test_relay_cuts_a_client_that_does_not_read_and_closes_the_sdk_side_with_the_handshake():
    """The relay reads the SDK's side as fast as it comes, cuts a client that leaves more than its buffer unread,
    and tells the SDK with a WebSocket Close frame (1001); it never stops reading the SDK meanwhile."""
    upstream = socket.create_server(("127.0.0.1", 0))
    got: dict = {"sent": 0, "tail": b""}
    frame = bytes([0x82, 127]) + struct.pack(">Q", 1 << 16) + bytes(1 << 16)  # a 64 KiB binary frame

    def sdk() -> None:
        """Answer the upgrade, then stream frames until the relay's Close frame, answered as the SDK answers it
        (64 MiB or 20 s at most)."""
        conn, _ = upstream.accept()
        with conn:
            conn.settimeout(20)
            head = b""
            while b"\r\n\r\n" not in head:
                head += conn.recv(4096)
            conn.sendall(b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n\r\n")
            conn.setblocking(False)
            deadline = time.monotonic() + 20
            while got["sent"] < 1 << 26 and time.monotonic() < deadline and len(got["tail"]) < 8:
                with contextlib.suppress(BlockingIOError):
                    got["tail"] += conn.recv(4096)
                try:
                    got["sent"] += conn.send(frame)
                except BlockingIOError:
                    time.sleep(0.001)
            got["ended_at"] = got["sent"]
            conn.setblocking(True)
            conn.sendall(bytes([0x88, 2]) + (1001).to_bytes(2, "big"))

    server = threading.Thread(target=sdk, daemon=True)
    server.start()
    relay = ws_relay.Relay("127.0.0.1", 0, upstream.getsockname()[1], client_buffer=1 << 18)
    try:
        client = socket.create_connection(("127.0.0.1", relay.port))
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        client.sendall(_upgrade_request())
        client.settimeout(10)
        assert client.recv(12) == b"HTTP/1.1 101"  # then it reads nothing more
        server.join(30)
        assert not server.is_alive() and relay.dropped == 1
        assert got["ended_at"] < 1 << 26  # the relay ended it, long before the SDK ran out
        assert got["tail"][:2] == bytes([0x88, 0x82])  # a masked Close frame ...
        mask, status = got["tail"][2:6], got["tail"][6:8]
        assert bytes(s ^ m for s, m in zip(status, mask[:2], strict=True)) == (1001).to_bytes(2, "big")  # going away
        deadline = time.monotonic() + 10  # the client's connection is cut: what it had not read is dropped
        with contextlib.suppress(ConnectionResetError):
            while client.recv(1 << 16) and time.monotonic() < deadline:
                pass
        assert time.monotonic() < deadline
        client.close()
    finally:
        t0 = time.monotonic()
        relay.close()
        assert time.monotonic() - t0 < 5
        upstream.close()
