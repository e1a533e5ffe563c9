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

Every other byte, the whole WebSocket stream included, goes through unchanged both ways. The relay is one
asyncio loop in one thread; :meth:`Relay.close` ends it and every connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading

OLD_NAME = b"foxglove.websocket.v1"
NEW_NAME = b"foxglove.sdk.v1"
HEADER = b"sec-websocket-protocol"
HEAD_LIMIT = 64 * 1024
"""Largest HTTP head read (and read buffer of a connection); a longer request is dropped."""
HEAD_TIMEOUT_S = 10.0
"""A connection that has not sent (or been answered) a complete HTTP head within this time is dropped."""
CHUNK = 1 << 16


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


async def _copy(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    while data := await reader.read(CHUNK):
        writer.write(data)
        await writer.drain()  # the far side's pace: a slow client slows its own stream only


class Relay:
    """Listens on ``host:port`` (0: any free port, see :attr:`port`) and relays each connection to
    ``127.0.0.1:upstream_port`` as the module docstring says.

    Raises:
        OSError: ``host:port`` cannot be bound (``errno.EADDRINUSE``: in use).
    """

    def __init__(self, host: str, port: int, upstream_port: int) -> None:
        self._upstream_port = upstream_port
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
        u_writer: asyncio.StreamWriter | None = None
        try:
            head = await asyncio.wait_for(c_reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            head, renamed = rewrite_offer(head)
            u_reader, u_writer = await asyncio.open_connection("127.0.0.1", self._upstream_port, limit=HEAD_LIMIT)
            u_writer.write(head)
            await u_writer.drain()
            answer = await asyncio.wait_for(u_reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            c_writer.write(rewrite_answer(answer) if renamed else answer)
            await c_writer.drain()
            # from here on the bytes of both directions, unchanged, until either side closes
            pipes = [asyncio.ensure_future(_copy(c_reader, u_writer)), asyncio.ensure_future(_copy(u_reader, c_writer))]
            try:
                await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for p in pipes:
                    p.cancel()
                await asyncio.gather(*pipes, return_exceptions=True)
        except (TimeoutError, OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            pass  # a client that goes away, or a request that is no HTTP head: drop the connection
        finally:
            for w in (c_writer, u_writer):
                if w is not None:
                    w.close()  # flushes what is buffered, then closes
                    with contextlib.suppress(OSError):
                        await w.wait_closed()
            self._conns.discard(task)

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
        """Stop listening and end every connection (after at most ``grace_s``), the loop and its thread."""
        if self._loop.is_closed():
            return
        try:
            asyncio.run_coroutine_threadsafe(self._shutdown(grace_s), self._loop).result(grace_s + 5.0)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
            if not self._thread.is_alive():
                self._loop.close()
