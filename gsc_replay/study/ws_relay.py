"""A TCP relay in front of foxglove-sdk's WebSocket server that also admits clients offering only the protocol's
old subprotocol name.

The Foxglove WebSocket protocol was specified as ``foxglove.websocket.v1``. foxglove-sdk (0.30.3) negotiates it
only under its new name ``foxglove.sdk.v1`` and answers a client that offers the old name alone with HTTP 400;
its Python API has no setting for the accepted names. The protocol is the same under both names (current
Foxglove and Lichtblick offer both), but older Foxglove apps, Lichtblick releases and roslibjs-foxglove offer
only the old one. So ``serve`` runs the SDK's server on an ephemeral port of 127.0.0.1 and listens on the
user's address with this relay, which touches the HTTP upgrade only:

- in the request, an offer of ``foxglove.websocket.v1`` without ``foxglove.sdk.v1`` gets ``foxglove.sdk.v1``
  added, so that the SDK accepts it;
- in the SDK's ``101 Switching Protocols`` answer to such a request, the chosen ``foxglove.sdk.v1`` becomes
  ``foxglove.websocket.v1`` again, the name that client offered (a client must see one of its own names).

Every other byte, the whole WebSocket stream included, goes through unchanged both ways. The relay reads the SDK's
side of a connection as fast as the SDK sends, whatever the client's pace, and holds at most
:data:`CLIENT_BUFFER` bytes that the client has not taken yet: a client that reads slower than the stream for
longer than that (a stalled one, too) is disconnected, so it costs the server a bounded amount of memory and
never holds up the SDK (whose ``stop`` waits for every connection it still has data for). When a client is gone
(or cut) the relay ends its connection to the SDK with the WebSocket closing handshake, added between two of the
client's frames, so that the SDK drops it at once instead of trying every message it holds for it. The relay is
one asyncio loop in one thread; :meth:`Relay.close` ends it and every connection within a bounded time.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import os
import socket
import struct
import threading

OLD_NAME = b"foxglove.websocket.v1"
NEW_NAME = b"foxglove.sdk.v1"
HEADER = b"sec-websocket-protocol"
HEAD_LIMIT = 64 * 1024
"""Largest HTTP head read (and read buffer of a connection); a longer request is dropped."""
HEAD_TIMEOUT_S = 10.0
"""A connection that has not sent (or been answered) a complete HTTP head within this time is dropped."""
CHUNK = 1 << 16
CLIENT_BUFFER = 2 << 20
"""Bytes of the SDK's stream a connection holds for a client that has not read them yet, on top of what the
kernel's socket buffers hold (a few MiB on Linux); one more byte and the client is disconnected (a Foxglove app
reconnects by itself)."""
CLOSE_TIMEOUT_S = 2.0
"""Time a closing connection gets to hand a client the bytes still buffered for it (or the SDK to answer the
closing handshake) before it is cut."""
MAX_FRAME_HEAD = 14
"""Longest WebSocket frame header: 2 bytes, an 8-byte length, a 4-byte mask."""
OP_CLOSE = 0x8
GOING_AWAY = 1001


def _protocol_lines(lines: list[bytes]) -> list[int]:
    return [i for i, line in enumerate(lines) if line.partition(b":")[0].strip().lower() == HEADER]


def rewrite_offer(head: bytes) -> tuple[bytes, bool]:
    """The client's HTTP head with ``foxglove.sdk.v1`` added to an offer of the old name alone, and whether it was
    added. The offered names (one header or several, comma-separated) become one header, in their order."""
    lines = head.split(b"\r\n")
    found = _protocol_lines(lines)
    offered = [name.strip() for i in found for name in lines[i].partition(b":")[2].split(b",") if name.strip()]
    if OLD_NAME not in offered or NEW_NAME in offered:
        return head, False
    merged = b"Sec-WebSocket-Protocol: " + b", ".join([*offered, NEW_NAME])
    lines = [merged if i == found[0] else line for i, line in enumerate(lines) if i == found[0] or i not in found]
    return b"\r\n".join(lines), True


def rewrite_answer(head: bytes) -> bytes:
    """The SDK's HTTP answer with a chosen ``foxglove.sdk.v1`` named ``foxglove.websocket.v1`` (only for a client
    whose offer :func:`rewrite_offer` extended)."""
    lines = head.split(b"\r\n")
    if not lines[0].startswith(b"HTTP/1.1 101"):
        return head
    for i in _protocol_lines(lines):
        name, _, value = lines[i].partition(b":")
        if value.strip() == NEW_NAME:
            lines[i] = name + b": " + OLD_NAME
    return b"\r\n".join(lines)


class _Frames:
    """Where a client's WebSocket stream to the SDK stands (frame headers parsed as the bytes pass): between two
    frames or inside one, and whether the client has sent its Close frame."""

    def __init__(self) -> None:
        self._head = b""
        self._left = 0
        self.closing = False

    @property
    def between(self) -> bool:
        """No frame is partly sent: one more frame can go in."""
        return not self._head and not self._left

    def feed(self, data: bytes) -> None:
        i = 0
        while i < len(data):
            if self._left:
                step = min(self._left, len(data) - i)
                self._left -= step
                i += step
                continue
            head = self._head + data[i:i + MAX_FRAME_HEAD - len(self._head)]
            parsed = _frame_head(head)
            if parsed is None:
                i += len(head) - len(self._head)
                self._head = head
                continue
            size, self._left, opcode = parsed
            i += size - len(self._head)
            self._head = b""
            self.closing |= opcode == OP_CLOSE


def _frame_head(buf: bytes) -> tuple[int, int, int] | None:
    """The header size, payload size and opcode of the WebSocket frame ``buf`` starts with (RFC 6455, 5.2); None
    while ``buf`` is shorter than its header."""
    if len(buf) < 2:
        return None
    n = buf[1] & 0x7F
    ext = {126: 2, 127: 8}.get(n, 0)
    size = 2 + ext + (4 if buf[1] & 0x80 else 0)
    if len(buf) < size:
        return None
    return size, int.from_bytes(buf[2:2 + ext], "big") if ext else n, buf[0] & 0x0F


def close_frame() -> bytes:
    """A client's Close frame, status 1001 (going away): masked, as a client's frames are."""
    mask = os.urandom(4)
    payload = GOING_AWAY.to_bytes(2, "big")
    return bytes([0x80 | OP_CLOSE, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i] for i, b in enumerate(payload))


async def _copy(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, frames: _Frames | None) -> None:
    """Client to SDK, at the SDK's pace (it reads whatever a client sends as it comes)."""
    while data := await reader.read(CHUNK):
        if frames is not None:
            frames.feed(data)
        writer.write(data)
        await writer.drain()


async def _forward(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, limit: int) -> str:
    """SDK to client, read as fast as the SDK sends: without waiting for the client, whose unread bytes queue in
    ``writer``'s buffer (waiting would leave them queued in the SDK, unbounded in bytes, and make its ``stop``
    wait for the client).

    Returns:
        ``"end"``: the SDK ended the connection; ``"gone"``: the client did; ``"slow"``: more than ``limit``
        bytes wait for the client (its connection is cut).
    """
    while data := await reader.read(CHUNK):
        if writer.transport.is_closing():
            return "gone"
        writer.write(data)
        if writer.transport.get_write_buffer_size() > limit:
            _abort(writer)
            return "slow"
    return "end"


async def _leave(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, frames: _Frames | None) -> None:
    """End a connection to the SDK whose client is gone with the WebSocket closing handshake, so that the SDK
    drops the client at once: cut without it, the SDK tries (and logs an error for) every message it still
    holds for the client. Waits at most :data:`CLOSE_TIMEOUT_S` for the SDK's end."""
    if frames is None or not frames.between:
        return  # no WebSocket, or the client left in the middle of a frame: nothing can be added
    if not frames.closing:
        writer.write(close_frame())
    with contextlib.suppress(TimeoutError, OSError):
        await asyncio.wait_for(_discard(reader), CLOSE_TIMEOUT_S)


async def _discard(reader: asyncio.StreamReader) -> None:
    while await reader.read(CHUNK):
        pass


def _abort(*writers: asyncio.StreamWriter | None) -> None:
    """Reset the connections at once, dropping what is still buffered for them (in the kernel's socket buffer too:
    closed without the reset, that would still wait there for a client that does not read)."""
    for w in writers:
        if w is None:
            continue
        sock = w.get_extra_info("socket")
        if sock is not None and sock.fileno() >= 0:  # -1: closed already
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        w.transport.abort()


async def _close(*writers: asyncio.StreamWriter | None) -> None:
    """Close the connections after handing over what is buffered for them, cutting them after
    :data:`CLOSE_TIMEOUT_S` (a client that does not read)."""
    open_ = [w for w in writers if w is not None]
    for w in open_:
        w.close()
    waits = [asyncio.ensure_future(w.wait_closed()) for w in open_]
    for f in waits:
        # a connection already gone ends its wait with an OSError: nothing to report
        f.add_done_callback(lambda f: f.cancelled() or f.exception())
    try:
        await asyncio.wait(waits, timeout=CLOSE_TIMEOUT_S)
    finally:  # also when cancelled by Relay.close
        _abort(*open_)  # a no-op for the closed ones
        for f in waits:
            f.cancel()


class Relay:
    """Listens on ``host:port`` (0: any free port, see :attr:`port`) and relays each connection to
    ``127.0.0.1:upstream_port`` as the module docstring says.

    Raises:
        OSError: ``host:port`` cannot be bound (``errno.EADDRINUSE``: in use).
    """

    def __init__(self, host: str, port: int, upstream_port: int, client_buffer: int = CLIENT_BUFFER) -> None:
        self._upstream_port = upstream_port
        self._client_buffer = client_buffer
        self.dropped = 0
        """Clients cut for leaving more than ``client_buffer`` bytes unread."""
        self._conns: set[asyncio.Task[None]] = set()
        self._loop = asyncio.new_event_loop()
        try:
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._handle, host, port, limit=HEAD_LIMIT))
        except BaseException:
            self._loop.close()
            raise
        self.port: int = self._server.sockets[0].getsockname()[1]
        self._thread = threading.Thread(target=self._loop.run_forever, name="foxglove-relay", daemon=True)
        self._thread.start()

    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._conns.add(task)
        writers = [c_writer]
        try:
            await self._connect(c_reader, writers)
        except asyncio.CancelledError:
            # Relay.close's grace is over: reset below. Not raised again: a handler task of asyncio.start_server
            # that ends cancelled is reported with a traceback (Python 3.11's StreamReaderProtocol).
            pass
        finally:
            _abort(*writers)  # a no-op for those closed already
            self._conns.discard(task)

    async def _connect(self, c_reader: asyncio.StreamReader, writers: list[asyncio.StreamWriter]) -> None:
        """Relay one client's connection (``writers``: the client's writer; the SDK's is appended) until either
        side ends it, then close both."""
        c_writer = writers[0]
        try:
            head = await asyncio.wait_for(c_reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            head, renamed = rewrite_offer(head)
            u_reader, u_writer = await asyncio.open_connection("127.0.0.1", self._upstream_port, limit=HEAD_LIMIT)
            writers.append(u_writer)
            u_writer.write(head)
            await u_writer.drain()
            answer = await asyncio.wait_for(u_reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            c_writer.write(rewrite_answer(answer) if renamed else answer)
            await c_writer.drain()
            frames = _Frames() if answer.startswith(b"HTTP/1.1 101") else None
            await self._relay(c_reader, c_writer, u_reader, u_writer, frames)
        except (TimeoutError, OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            pass  # a client that goes away, or a request that is no HTTP head: drop the connection
        await _close(*writers)

    async def _relay(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter,
                     u_reader: asyncio.StreamReader, u_writer: asyncio.StreamWriter, frames: _Frames | None) -> None:
        """The bytes of both directions, unchanged, until either side ends (``frames``: the client's WebSocket
        stream, None when the SDK refused the upgrade)."""
        up = asyncio.ensure_future(_copy(c_reader, u_writer, frames))
        down = asyncio.ensure_future(_forward(u_reader, c_writer, self._client_buffer))
        try:
            done, _ = await asyncio.wait([up, down], return_when=asyncio.FIRST_COMPLETED)
        finally:
            up.cancel()
            down.cancel()
            await asyncio.gather(up, down, return_exceptions=True)
        if down in done and down.exception() is None and down.result() == "end":
            return  # the SDK ended it: the client gets what is left (the caller closes both)
        if down in done and down.exception() is None and down.result() == "slow":
            self.dropped += 1
        await _leave(u_reader, u_writer, frames)

    async def _shutdown(self, grace_s: float) -> None:
        self._server.close()
        if self._conns:
            # connections whose SDK side has closed finish forwarding what they hold; the rest are cut
            _, pending = await asyncio.wait(set(self._conns), timeout=grace_s)
            for t in pending:
                t.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        await self._server.wait_closed()

    def close(self, grace_s: float = 2.0) -> None:
        """Stop listening and end every connection, the loop and its thread, in at most ``grace_s`` plus a few
        seconds whatever the clients do (they are cut after ``grace_s``); raises nothing."""
        if self._loop.is_closed():
            return
        try:
            asyncio.run_coroutine_threadsafe(self._shutdown(grace_s), self._loop).result(grace_s + 5.0)
        except concurrent.futures.TimeoutError:
            pass  # a connection that would not end: the loop stops with it below
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
            if not self._thread.is_alive():
                self._loop.close()
