"""Limits that keep one client from hurting the others: what a request, a connection and a stream
client may cost the server before it is refused or closed.

Three layers, from the socket up (each one documented in docs/server.md, "Limits"):

- ``guarded_http_protocol(settings)``: uvicorn's httptools protocol with a connection cap and a
  request deadline. A TCP connection over ``max_connections`` (HTTP and WebSocket together) is
  answered ``503`` and closed at once, before a byte of it is read, so the sockets already open
  (sensors, pose clients) go on. A request whose headers and body have not all arrived within
  ``request_timeout_s`` of its first byte (or of the connection, for one that sends nothing) is
  answered ``408`` and closed: half-sent requests no longer hold a file descriptor forever.
- ``RequestGuard``: ASGI middleware in front of the routes. A browser page on another origin
  (``Origin`` neither this server's own nor in ``allowed_origins``) may not open a WebSocket
  (accepted, then closed with ``CLOSE_ORIGIN`` 4403 and the reason) nor send a write (403);
  requests without an ``Origin`` (sensors, Unity, scripts) are not affected. With a token set,
  every request that is not a read (``GET``/``HEAD``/``OPTIONS``) must carry it, and it is checked
  on the headers, before the body is read: a missing or wrong token gets 401 and the connection is
  closed with the body unread. The body is then counted as it arrives against the route's limit
  (``BodyLimit``): a ``Content-Length`` over it gets 413 at once, a chunked body 413 as soon as it
  passes it; the route sees the body only when it is complete and within the limit. After a 413
  the rest of the body is read and dropped (at most ``LINGER_BYTES`` for ``LINGER_S``) before the
  connection closes: closing a socket with unread data resets it, and a client still sending would
  lose the answer.
- ``guarded_ws_protocol()``: uvicorn's sans-I/O WebSocket protocol, except that a connection it
  fails (a message over ``max_message_bytes``: 1009, also when it comes in fragments) keeps being
  read and dropped until the client closes, for ``LINGER_S`` at most, so the close frame reaches a
  client that is still sending instead of a reset.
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
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from starlette.datastructures import Headers, QueryParams

from server.auth import presented_token, token_ok

log = logging.getLogger(__name__)

READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
WS_POLICY_VIOLATION = 1008
CLOSE_ORIGIN = 4403  # a WebSocket from a browser page on another origin
LINGER_S = 2.0  # after refusing a body (or failing a WebSocket), how long the rest is read and dropped
LINGER_BYTES = 8 * 1024 * 1024
_ORIGIN_LOG_EVERY_S = 10.0  # one log line per refused origin per this many seconds


# --- browser origins -----------------------------------------------------------------------------------


def _host_port(host: str, default_port: int) -> tuple[str, int] | None:
    """``"name:port"``, ``"[v6]:port"`` or ``"name"`` -> (lower-case name, port); None if malformed."""
    host = host.strip().lower()
    if host.startswith("["):
        name, _, rest = host[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    else:
        name, _, port = host.partition(":")
    if not name or (port and not port.isdigit()):
        return None
    return name, int(port) if port else default_port


def same_origin(origin: str, host: str | None, scheme: str) -> bool:
    """True when ``origin`` (a browser's ``Origin`` header) names the server the request reached:
    its scheme matches the request's and its host and port are the ``Host`` header's."""
    scheme_of = {"http": "http", "ws": "http", "https": "https", "wss": "https"}
    o_scheme, sep, o_host = origin.strip().lower().partition("://")
    if not sep or host is None or scheme_of.get(o_scheme) != scheme_of.get(scheme, scheme):
        return False
    default = 443 if o_scheme == "https" else 80
    mine, theirs = _host_port(host, default), _host_port(o_host.rstrip("/"), default)
    return mine is not None and mine == theirs


def parse_origins(text: str | None) -> frozenset[str]:
    """``allowed_origins`` (comma-separated ``scheme://host[:port]``, or ``*``) -> normalised set."""
    return frozenset(o.strip().lower().rstrip("/") for o in (text or "").split(",") if o.strip())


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
    """ASGI middleware: the origin and the token checked on the headers, then the body counted
    against its route's limit."""

    def __init__(self, app: Any, *, token: str | None, max_body_bytes: int,
                 limits: Sequence[BodyLimit] = (), allowed_origins: str | None = None,
                 metrics: Any = None) -> None:
        self.app = app
        self.token = token
        self.max_body_bytes = int(max_body_bytes)
        self._limits = [(b.method.upper(), re.compile(b.path), int(b.max_bytes)) for b in limits]
        self.allowed_origins = parse_origins(allowed_origins)
        self.metrics = metrics
        self._logged: dict[str, float] = {}  # "kind origin" -> when it was last logged

    def origin_ok(self, scope: dict, headers: Headers) -> bool:
        origin = headers.get("origin")
        if origin is None or "*" in self.allowed_origins:
            return True
        if origin.strip().lower().rstrip("/") in self.allowed_origins:
            return True
        return same_origin(origin, headers.get("host"), scope.get("scheme", "http"))

    def _refused_origin(self, kind: str, scope: dict, origin: str) -> str:
        """Count and log (once per kind and origin per ``_ORIGIN_LOG_EVERY_S``) a refusal; returns its reason."""
        if self.metrics is not None:
            from server.metrics import labels

            self.metrics.inc("movin_origin_refused_total", labels(kind=kind))
        now = time.monotonic()
        key = f"{kind} {origin[:200]}"
        if now - self._logged.get(key, -1e9) >= _ORIGIN_LOG_EVERY_S:
            if len(self._logged) > 1000:
                self._logged.clear()
            self._logged[key] = now
            log.warning("refused a %s to %s from a page on origin %r: not this server's origin and not in "
                        "allowed_origins", kind, scope.get("path", "?"), origin[:200])
        return f"origin {origin[:80]} not allowed"

    async def _refuse_websocket(self, scope: dict, receive: Any, send: Any, origin: str) -> None:
        reason = self._refused_origin("websocket", scope, origin)
        message = await receive()
        if message["type"] != "websocket.connect":
            return
        # Accepted, then closed: the page sees the code and the reason (a refused handshake would
        # show it only a bare 1006), and nothing else happens on the socket.
        await send({"type": "websocket.accept"})
        await send({"type": "websocket.close", "code": CLOSE_ORIGIN, "reason": reason[:120]})

    def limit_for(self, method: str, path: str) -> int:
        for m, pattern, max_bytes in self._limits:
            if m == method and pattern.fullmatch(path):
                return max_bytes
        return self.max_body_bytes

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "websocket":
            headers = Headers(scope=scope)
            if not self.origin_ok(scope, headers):
                await self._refuse_websocket(scope, receive, send, headers["origin"])
                return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        method = scope["method"].upper()
        if method not in READ_METHODS and not self.origin_ok(scope, headers):
            reason = self._refused_origin("write", scope, headers["origin"])
            await _respond(send, 403, f"{reason} to write to this server (its own origin and allowed_origins "
                                      "may)", close=True)
            return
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
                # A client waiting for "100 Continue" has sent nothing: nothing to drain.
                waits = "100-continue" in headers.get("expect", "").lower()
                await _respond(send, 413, _too_large(method, scope["path"], limit), close=True,
                               drain=None if waits else receive)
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
                more = message.get("more_body", False)
                await _respond(send, 413, _too_large(method, scope["path"], limit), close=True,
                               drain=receive if more else None)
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
                   extra: Sequence[tuple[bytes, bytes]] = (), drain: Any = None) -> None:
    """Answer ``status`` with ``{"detail": ...}``. ``drain``: the request's ``receive``, when the
    client may still be sending its body: the whole answer is written, then the rest of the body is
    read and dropped (``LINGER_BYTES``, ``LINGER_S`` at most) before the response ends and the
    server closes the connection, so the close does not reset the connection under the answer."""
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *extra]
    if close:  # the body was not read: do not let the client go on sending it on this connection
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": drain is not None})
    if drain is None:
        return
    try:
        await asyncio.wait_for(_discard_body(drain), LINGER_S)
    except asyncio.TimeoutError:
        pass
    await send({"type": "http.response.body", "body": b""})


async def _discard_body(receive: Any) -> None:
    dropped = 0
    while dropped < LINGER_BYTES:
        message = await receive()
        if message["type"] != "http.request":
            return
        dropped += len(message.get("body", b""))
        if not message.get("more_body", False):
            return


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


# --- WebSocket connections failed by the protocol layer ------------------------------------------------


def guarded_ws_protocol() -> Any:
    """uvicorn's sans-I/O WebSocket protocol with a lingering close after a protocol failure (see the
    module docstring); ``"auto"`` when that implementation is missing."""
    try:
        from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
    except ImportError:  # pragma: no cover - uvicorn older than the sans-I/O protocol
        return "auto"

    class LingeringWebSocketProtocol(WebSocketsSansIOProtocol):
        _lingering = False

        def handle_parser_exception(self) -> None:
            # The parent writes the close frame (1009 for a message too big) and closes the socket at
            # once; with the client's data still unread that close is a reset, and the close frame
            # never leaves. Here: the frame, then end of our side, then read and drop until the
            # client closes (or LINGER_S).
            assert self.conn.close_sent is not None
            self.queue.put_nowait({"type": "websocket.disconnect", "code": self.conn.close_sent.code,
                                   "reason": self.conn.close_sent.reason})
            self.transport.write(b"".join(self.conn.data_to_send()))
            self.close_sent = True
            self._lingering = True
            if self.transport.can_write_eof():
                self.transport.write_eof()
            self.read_paused = False
            self.transport.resume_reading()
            # As the close timer: the app returning (it sees the disconnect at once) must not close
            # the socket under the close frame either; the parent cancels it when the socket goes.
            self.close_timer = self.loop.call_later(LINGER_S, self.transport.close)

        def data_received(self, data: bytes) -> None:
            if self._lingering:
                return  # the rest of a refused message: dropped unparsed
            super().data_received(data)

        def eof_received(self) -> bool | None:
            if self._lingering:
                self.transport.close()
            return None

    return LingeringWebSocketProtocol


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
