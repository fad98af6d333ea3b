"""Limits that keep one client from hurting the others: what a request, a connection and a stream
client may cost the server before it is refused or closed.

Three layers, from the socket up (each one documented in docs/server.md, "Limits"):

- ``guarded_http_protocol(settings)``: uvicorn's httptools protocol with a connection cap and a
  request deadline. A TCP connection over ``max_connections`` (HTTP and WebSocket together) is
  answered ``503`` and closed at once, before a byte of it is read, so the sockets already open
  (sensors, pose clients) go on. A request whose headers and body have not all arrived within
  ``request_timeout_s`` of its first byte (or of the connection, for one that sends nothing) is
  answered ``408`` and closed: half-sent requests no longer hold a file descriptor forever.
- ``RequestGuard``: ASGI middleware in front of the routes. With a token set, every request that
  is not a read (``GET``/``HEAD``/``OPTIONS``) must carry it, and it is checked on the headers,
  before the body is read: a missing or wrong token gets 401 and the connection is closed with the
  body unread. The body is then counted as it arrives against the route's limit (``BodyLimit``):
  a ``Content-Length`` over it gets 413 at once, a chunked body 413 as soon as it passes it; the
  route sees the body only when it is complete and within the limit.
- ``send_within(websocket, payload, timeout)``: the one slow-client rule of every stream
  (``/ws/pose``, ``/ws/points``): a message that the socket has not taken within
  ``client_timeout_s`` raises ``ClientStalled`` and the stream closes the client. With the
  WebSocket pings (every ``client_timeout_s``, closed when unanswered for ``client_timeout_s``;
  set in ``server.main.uvicorn_config``), a client that stops reading is closed within about
  ``2 * client_timeout_s``, whether its kernel buffers fill (the send blocks) or not (the ping
  goes unanswered).
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from starlette.datastructures import Headers, QueryParams

from server.auth import presented_token, token_ok

log = logging.getLogger(__name__)

READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
WS_POLICY_VIOLATION = 1008


# --- per-route body limits, authentication before the body ------------------------------------------


@dataclass(frozen=True)
class BodyLimit:
    """Requests whose method is ``method`` and whose path matches ``path`` may send ``max_bytes``."""

    method: str
    path: str  # a regular expression, matched against the whole path
    max_bytes: int


def body_limits(settings: Any) -> tuple[BodyLimit, ...]:
    """The routes allowed more than ``max_body_bytes``: a calibration document inlines its background."""
    return (BodyLimit("PUT", r"/api/sensors/[^/]+/calibration", settings.max_calibration_bytes),)


class RequestGuard:
    """ASGI middleware: token check on the headers, then the body counted against its route's limit."""

    def __init__(self, app: Any, *, token: str | None, max_body_bytes: int,
                 limits: Sequence[BodyLimit] = ()) -> None:
        self.app = app
        self.token = token
        self.max_body_bytes = int(max_body_bytes)
        self._limits = [(b.method.upper(), re.compile(b.path), int(b.max_bytes)) for b in limits]

    def limit_for(self, method: str, path: str) -> int:
        for m, pattern, max_bytes in self._limits:
            if m == method and pattern.fullmatch(path):
                return max_bytes
        return self.max_body_bytes

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        method = scope["method"].upper()
        if method not in READ_METHODS and not token_ok(
                self.token, presented_token(headers, QueryParams(scope.get("query_string", b"")))):
            await _respond(send, 401, "Unauthorized", close=True, extra=[(b"www-authenticate", b"Bearer")])
            return
        limit = self.limit_for(method, scope["path"])
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.isdigit() or len(declared) > 18:
                await _respond(send, 400, f"invalid Content-Length header {declared[:40]!r}", close=True)
                return
            if int(declared) > limit:
                await _respond(send, 413, _too_large(method, scope["path"], limit), close=True)
                return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # the client went away before its body was complete
            body = message.get("body", b"")
            size += len(body)
            if size > limit:
                await _respond(send, 413, _too_large(method, scope["path"], limit), close=True)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> dict:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body only http.disconnect comes

        await self.app(scope, replay, send)


def _too_large(method: str, path: str, limit: int) -> str:
    return f"request body over {limit} bytes, the limit of {method} {path}"


async def _respond(send: Any, status: int, detail: str, *, close: bool,
                   extra: Sequence[tuple[bytes, bytes]] = ()) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *extra]
    if close:  # the body was not read: do not let the client go on sending it on this connection
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


# --- connections: a cap and a deadline for incomplete requests ----------------------------------------


def _raw_response(status: int, reason: str, text: str) -> bytes:
    body = text.encode()
    return (f"HTTP/1.1 {status} {reason}\r\ncontent-type: text/plain; charset=utf-8\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n\r\n").encode() + body


def guarded_http_protocol(max_connections: int, request_timeout_s: float) -> Any:
    """uvicorn's httptools protocol class with a connection cap and a request deadline (see module doc).

    Returns ``"auto"`` (uvicorn's own choice, unguarded, with a warning) when httptools is missing.
    """
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    except ImportError:  # pragma: no cover - httptools comes with uvicorn[standard]
        log.warning("httptools is not installed: no connection cap and no request timeout")
        return "auto"

    refusal = _raw_response(503, "Service Unavailable", f"too many connections (max {max_connections})\n")
    timed_out = _raw_response(408, "Request Timeout", f"request incomplete after {request_timeout_s:g} s\n")

    class GuardedHttpToolsProtocol(HttpToolsProtocol):
        _deadline: asyncio.TimerHandle | None = None
        _refused = False

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > max_connections:  # this one is counted already
                self.logger.warning("refused a connection: %d open (max_connections %d)",
                                    len(self.connections) - 1, max_connections)
                self._refused = True
                # Answered once its request is in (a client reads the answer to what it sent, and
                # closing with its request unread would reset the connection), or after a second.
                self._deadline = self.loop.call_later(1.0, self._refuse)
                return
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self._refused:  # read and dropped, unparsed
                self._refuse()
                return
            super().data_received(data)

        def _refuse(self) -> None:
            self._disarm()
            if not self.transport.is_closing():
                self.transport.write(refusal)
                self.transport.close()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._disarm()

        def handle_websocket_upgrade(self) -> None:
            self._disarm()  # the handshake is complete; the WebSocket has its own pings
            super().handle_websocket_upgrade()

        def _arm(self) -> None:
            self._disarm()
            self._deadline = self.loop.call_later(request_timeout_s, self._expire)

        def _disarm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _expire(self) -> None:
            self._deadline = None
            if self.transport.is_closing():
                return
            if self.cycle is None or not self.cycle.response_started:
                self.transport.write(timed_out)
            self.transport.close()

    return GuardedHttpToolsProtocol


# --- stream clients that do not read ---------------------------------------------------------------


class ClientStalled(Exception):
    """A stream client did not take a message within the send deadline."""


async def send_within(websocket: Any, payload: str | bytes, timeout: float) -> None:
    """Send one message; ``ClientStalled`` if the socket has not taken it within ``timeout`` seconds."""
    send = websocket.send_bytes(payload) if isinstance(payload, bytes) else websocket.send_text(payload)
    try:
        await asyncio.wait_for(send, timeout)
    except asyncio.TimeoutError:
        raise ClientStalled(f"a message waited {timeout:g} s for the client to read") from None


async def close_stalled(websocket: Any, metrics: Any, sensor: str, kind: str, timeout: float = 1.0) -> None:
    """Count (``movin_clients_stalled_total``) and close a stalled client: a close frame if it still
    fits within ``timeout``, else the WebSocket layer drops the connection when its own timeout ends."""
    if metrics is not None:
        from server.metrics import labels

        metrics.inc("movin_clients_stalled_total", labels(sensor=sensor, kind=kind))
    try:
        await asyncio.wait_for(websocket.close(code=WS_POLICY_VIOLATION, reason="client does not read"), timeout)
    except (asyncio.TimeoutError, RuntimeError, OSError):
        pass
