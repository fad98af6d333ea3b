"""``movin send SOURCE --to ws://HOST:PORT --sensor NAME [--token T]``: a sensor driver for a remote server.

Run on the machine the sensor is plugged into. It opens SOURCE (``sensors.open_source``), streams
each frame to the server's ingest ``/ws/lidar/NAME`` as one binary ``MOVL`` message
(docs/protocol.md; the encoder is ``formats.protocol.encode_lidar_frame``, which imports no
FastAPI) and prints a rate line every ``--report`` seconds: frames/s, points/frame, dropped.

- Files (and the simulator) are paced by their own timestamps and stamped with this machine's
  clock when sent, as a live driver would stamp them; devices are sent as they arrive, with the
  device's (repaired) timestamps.
- The source is read on its own thread into a queue of ``QUEUE_FRAMES`` that drops the oldest:
  when the network or the server is slower than the sensor, frames are dropped and counted,
  never delayed.
- When the server goes away (restart, network drop) or will not keep the connection, ``send``
  reconnects by itself after a back-off (``Backoff``): ``BACKOFF_S`` doubling to ``MAX_BACKOFF_S``,
  each wait drawn within +-``JITTER`` of that so that many drivers do not come back in step. It
  starts again from ``BACKOFF_S`` only after a connection that stayed up ``STABLE_S`` and sent
  frames, so a server that accepts and then closes at once is not hammered. Frames meanwhile are
  dropped (the cap is a few seconds: that is what a restart costs a sensor). Each time a
  connection ends it prints why: the close code and reason the server gave, "message too big"
  when the server sent more than ``MAX_MESSAGE_BYTES`` at once, or that it dropped without a close
  frame; reasons are cut to ``REASON_CHARS`` and a reason repeated many times in a row is printed
  every ``REPEAT_EVERY`` times, with the count. A server that stops taking frames (it hangs, or
  its network does) would block a send forever: a frame not taken within ``SEND_TIMEOUT_S`` drops
  the connection ("stalled") and the back-off goes on from there.
- A wrong or missing token (the server's ``MOVIN_TOKEN``; WebSocket close 1008) ends it at once
  with a message saying so, exit status 3; a sensor name the server refuses (fed by the server's
  own source, or taken over by another driver; close 4409) ends it with status 4.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import quote

import numpy as np

from formats.protocol import SENSOR_NAME, encode_lidar_frame, valid_sensor_name
from formats.queues import DropQueue
from formats.sources import SourceError

QUEUE_FRAMES = 2
BACKOFF_S = 0.25
MAX_BACKOFF_S = 4.0
JITTER = 0.25  # each wait is drawn in [1 - JITTER, 1 + JITTER] x the nominal one (never over the cap)
STABLE_S = 5.0  # a connection up this long, with frames sent on it, resets the back-off
MAX_MESSAGE_BYTES = 2 ** 20  # the largest message taken from the server (its answers are small JSON)
SEND_TIMEOUT_S = 10.0  # a frame the server has not taken for this long: the connection is dropped
REASON_CHARS = 100
REPEAT_EVERY = 10
CLOSE_NAMES = {1000: "normal closure", 1001: "going away", 1002: "protocol error", 1003: "unsupported data",
               1006: "dropped without a close frame", 1007: "invalid data", 1008: "policy violation",
               1009: "message too big", 1011: "internal error", 1012: "service restart", 1013: "try again later",
               4403: "origin not allowed", 4409: "superseded"}
CLOSE_POLICY = 1008  # server.auth: missing or wrong token
CLOSE_SUPERSEDED = 4409  # server.ingest: the sensor is fed by someone else
EXIT_TOKEN = 3
EXIT_REFUSED = 4


@dataclass
class SendStats:
    sent: int = 0
    points: int = 0  # points sent, for points/frame
    dropped: int = 0  # frames read from the source but never sent (queue full, no connection)
    reconnects: int = 0
    server_errors: int = 0  # error messages the server answered with


class Backoff:
    """Waits between connection attempts: ``base * 2**n`` capped at ``cap``, jittered by +-``jitter``."""

    def __init__(self, base: float = BACKOFF_S, cap: float = MAX_BACKOFF_S, jitter: float = JITTER,
                 rand: Callable[[], float] = random.random) -> None:
        if not 0 < base <= cap or not 0 <= jitter < 1:
            raise ValueError(f"Backoff: need 0 < base <= cap and 0 <= jitter < 1, got {base}, {cap}, {jitter}")
        self.base, self.cap, self.jitter, self._rand = base, cap, jitter, rand
        self.failures = 0

    def next(self) -> float:
        """The wait before the next attempt (and one more failure counted)."""
        nominal = min(self.cap, self.base * 2.0 ** min(self.failures, 30))
        self.failures += 1
        return min(self.cap, nominal * (1.0 + self.jitter * (2.0 * self._rand() - 1.0)))

    def reset(self) -> None:
        self.failures = 0


def close_reason(error: Exception) -> str:
    """Why a connection ended, from a ``websockets`` ConnectionClosed (or another error), bounded."""
    rcvd, sent = getattr(error, "rcvd", None), getattr(error, "sent", None)

    def say(close) -> str:
        name = CLOSE_NAMES.get(close.code, "")
        reason = close.reason[:REASON_CHARS] + ("..." if len(close.reason) > REASON_CHARS else "")
        return f"{close.code}{f' {name}' if name else ''}{f': {reason}' if reason and reason != name else ''}"

    if rcvd is not None:
        return f"the server closed it ({say(rcvd)})"
    if sent is not None and sent.code == 1009:
        return f"the server sent a message too big (over {MAX_MESSAGE_BYTES} bytes; closed with {say(sent)})"
    if sent is not None:
        return f"closed from this side ({say(sent)})"
    if hasattr(error, "rcvd"):
        return "the connection dropped without a close frame (1006)"
    return f"{type(error).__name__}: {str(error)[:REASON_CHARS]}"


class Refused(Exception):
    """The server will not take this driver's frames; retrying cannot help."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.exit_code = code


class Sender:
    def __init__(self, source, url: str, sensor: str, *, token: str | None = None, max_frames: int = 0,
                 report_s: float = 5.0, print_fn: Callable[[str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, profile: str | None = None) -> None:
        self.source = source
        # the scan pattern, when known: given, or the source's own (the simulator's)
        self.profile = profile if profile is not None else getattr(source, "profile", None)
        self.endpoint = ingest_url(url, sensor, self.profile)
        self.sensor = sensor
        self.token = token
        self.max_frames = int(max_frames)
        self.report_s = float(report_s)
        self.print = print_fn or (lambda line: print(line, flush=True))
        self.clock = clock
        self.stats = SendStats()
        self.queue: DropQueue[tuple[float, np.ndarray]] = DropQueue(QUEUE_FRAMES)
        self._stop = threading.Event()
        self._reader_error: BaseException | None = None
        self._connected = False
        self._ever_connected = threading.Event()
        self._window = (clock(), 0, 0)  # (since, sent, points) of the current rate line
        self.backoff = Backoff()
        self._last_why: str | None = None
        self._repeats = 0
        self._ws = None  # the connection streaming now, for the stall watchdog
        self._send_started: float | None = None  # time.monotonic() when the send in progress began
        self._stalled = False

    # --- the source thread ------------------------------------------------------------------

    def _read(self) -> None:
        try:
            while not self._ever_connected.wait(0.2):  # nothing is read (or lost) before the first connection
                if self._stop.is_set():
                    return
            due = None
            previous = None
            for frame in self.source.frames():
                if self._stop.is_set():
                    return
                if self.source.live:
                    stamp = frame.timestamp
                else:  # a file: at its own pace, stamped with this machine's clock
                    now = time.perf_counter()
                    if previous is not None:
                        due += float(np.clip(frame.timestamp - previous, 0.0, 1.0))
                        if due > now and self._stop.wait(due - now):
                            return
                        if time.perf_counter() - due > 1.0:  # stalled: restart the schedule, no burst
                            due = time.perf_counter()
                    else:
                        due = now
                    previous = frame.timestamp
                    stamp = time.time()
                if not self._connected:
                    self.stats.dropped += 1  # no server: the frame is lost, not delayed
                    continue
                self.queue.put((stamp, frame.points))
        except BaseException as e:  # noqa: BLE001 - reported by the main loop, which then ends
            self._reader_error = e
        finally:
            self.queue.close()

    # --- the connection ---------------------------------------------------------------------

    def run(self) -> int:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
        from websockets.sync.client import connect

        reader = threading.Thread(target=self._read, name="send-source", daemon=True)
        reader.start()
        threading.Thread(target=self._watch_sends, name="send-watchdog", daemon=True).start()
        previous_handler = self._stop_on_interrupt()
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        self.print(f"send: {self.source.name} -> {self.endpoint}")
        try:
            while not self._done():
                try:
                    ws = connect(self.endpoint, additional_headers=headers, open_timeout=5, close_timeout=2,
                                 max_size=MAX_MESSAGE_BYTES, compression=None)
                except InvalidURI as e:
                    raise Refused(f"movin send: bad --to URL: {e}", 2) from None
                except InvalidStatus as e:
                    status = e.response.status_code
                    if status in (401, 403):
                        raise Refused(self._token_message(), EXIT_TOKEN) from None
                    self._wait_retry(f"the server answered HTTP {status}")
                    continue
                except (OSError, InvalidHandshake, TimeoutError) as e:
                    self._wait_retry(f"cannot reach the server ({type(e).__name__}: {str(e)[:REASON_CHARS]})")
                    continue
                if self.stats.reconnects or self.stats.sent:
                    self.print(f"send: connected again to {self.endpoint}")
                up_since, sent_before = time.monotonic(), self.stats.sent
                self._stalled = False
                try:
                    with ws:
                        self._ws = ws
                        self._connected = True
                        self._ever_connected.set()
                        self._stream(ws)
                except ConnectionClosed as e:
                    self._connected = False
                    self.queue.clear()
                    code = e.rcvd.code if e.rcvd is not None else None
                    if code == CLOSE_POLICY:
                        raise Refused(self._token_message(), EXIT_TOKEN) from None
                    if code == CLOSE_SUPERSEDED:
                        reason = self._last_error or (e.rcvd.reason if e.rcvd else "")
                        raise Refused(f"movin send: the server refused sensor {self.sensor!r}: {reason}",
                                      EXIT_REFUSED) from None
                    if self._done():
                        break
                    self.stats.reconnects += 1
                    self._ended(up_since, sent_before)
                    self._wait_retry(f"connection lost: {self._stall_or(close_reason(e))}")
                except OSError as e:  # the network went away under the socket
                    self.queue.clear()
                    self.stats.reconnects += 1
                    self._ended(up_since, sent_before)
                    why = f"{type(e).__name__}: {str(e)[:REASON_CHARS]}"
                    self._wait_retry(f"connection lost: {self._stall_or(why)}")
                finally:
                    self._connected = False
                    self._ws = None
        except Refused as e:
            print(str(e), file=sys.stderr, flush=True)
            return e.exit_code
        except KeyboardInterrupt:
            pass
        finally:
            if previous_handler is not None:
                signal.signal(signal.SIGINT, previous_handler)
            self._stop.set()
            self.source.close()
            reader.join(2.0)
            self.report(final=True)
        if self._reader_error is not None:
            self.print(f"movin send: the source stopped: {self._reader_error}")
            return 1
        return 0

    def _stall_or(self, why: str) -> str:
        return f"the server took no frame for {SEND_TIMEOUT_S:g} s (stalled)" if self._stalled else why

    def _watch_sends(self) -> None:
        """Drop a connection whose send has waited ``SEND_TIMEOUT_S``: shutting the socket down makes
        the blocked send raise, and the main loop reconnects."""
        while not self._stop.wait(0.25):
            started, ws = self._send_started, self._ws
            if started is None or ws is None or time.monotonic() - started <= SEND_TIMEOUT_S:
                continue
            self._stalled = True
            try:
                ws.socket.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _ended(self, up_since: float, sent_before: int) -> None:
        """A connection ended: only one that stayed up ``STABLE_S`` and carried frames resets the back-off."""
        if time.monotonic() - up_since >= STABLE_S and self.stats.sent > sent_before:
            self.backoff.reset()

    _last_error: str | None = None

    def _stop_on_interrupt(self):
        """Ctrl-C (SIGINT) asks the loops to stop, at their next check (0.2 s at most while
        streaming), instead of raising KeyboardInterrupt wherever the main thread is: raised inside
        the websocket library's send or close it could leave the process hanging (seen once in
        CI: killed 15 s after the signal). A second Ctrl-C raises at once. Returns the previous
        handler (None off the main thread, where signals cannot be handled)."""
        if threading.current_thread() is not threading.main_thread():
            return None

        def interrupt(signum, frame):
            if self._stop.is_set():
                raise KeyboardInterrupt
            self._stop.set()

        return signal.signal(signal.SIGINT, interrupt)

    def _stream(self, ws) -> None:

        last_report = self.clock()
        while not self._done():
            item = self.queue.get(0.2)
            if item is not None:
                stamp, points = item
                self._send_started = time.monotonic()
                try:
                    ws.send(encode_lidar_frame(stamp, points))
                finally:
                    self._send_started = None
                self.stats.sent += 1
                self.stats.points += len(points)
            self._drain_errors(ws)
            now = self.clock()
            if now - last_report >= self.report_s:
                last_report = now
                self.report()
        ws.close()

    def _drain_errors(self, ws) -> None:
        """Print what the server answered (errors name the frame); raises ConnectionClosed when closed."""
        while True:
            try:
                message = ws.recv(timeout=0)
            except TimeoutError:
                return
            self.stats.server_errors += 1
            try:
                text = json.loads(message).get("message", message)
            except (ValueError, AttributeError):
                text = message
            self._last_error = str(text)
            if self.stats.server_errors <= 5 or self.stats.server_errors % 100 == 0:
                self.print(f"send: the server says: {text}")

    def _wait_retry(self, why: str) -> None:
        delay = self.backoff.next()
        if why == self._last_why:
            self._repeats += 1
        else:
            self._last_why, self._repeats = why, 1
        if self._repeats <= 3 or self._repeats % REPEAT_EVERY == 0:
            again = f" ({self._repeats} times in a row)" if self._repeats > 1 else ""
            self.print(f"send: {why}{again}; retrying in {delay:.2f} s")
        self._stop.wait(delay)

    def _token_message(self) -> str:
        what = "refused the token given (wrong token)" if self.token else "requires a token and none was given"
        return (f"movin send: the server at {self.endpoint} {what}: WebSocket close 1008; pass the server's "
                "MOVIN_TOKEN with --token T or the MOVIN_TOKEN variable")

    def _done(self) -> bool:
        if self._stop.is_set() or (self.max_frames and self.stats.sent >= self.max_frames):
            return True
        return self.queue.drained

    def report(self, final: bool = False) -> str:
        now = self.clock()
        since, sent0, points0 = self._window
        sent, points = self.stats.sent - sent0, self.stats.points - points0
        self._window = (now, self.stats.sent, self.stats.points)
        if final:
            sent, points = self.stats.sent, self.stats.points
        rate = sent / (now - since) if now > since and not final else 0.0
        dropped = self.stats.dropped + self.queue.dropped + self.source.stats.dropped
        line = (f"send: {rate:.1f} frames/s, {points / sent if sent else 0:.0f} points/frame, {dropped} dropped "
                f"(sent {self.stats.sent}, reconnects {self.stats.reconnects}, "
                f"malformed {self.source.stats.malformed}, clock jumps {self.source.stats.clock_jumps})")
        if final:
            line = line.replace(f"{rate:.1f} frames/s, ", "done: ", 1)
        self.print(line)
        return line


def ingest_url(url: str, sensor: str, profile: str | None = None) -> str:
    """``ws://HOST:PORT`` (or ``http://``) -> ``ws://HOST:PORT/ws/lidar/SENSOR`` (``?profile=NAME``
    with a sensor profile: the server's calibration then knows the scan pattern)."""
    if url.startswith("http://") or url.startswith("https://"):
        url = "ws" + url[4:]
    if not url.startswith(("ws://", "wss://")):
        raise ValueError(f"--to must be ws://HOST:PORT (or wss://), got {url!r}")
    base = url.rstrip("/")
    if "/ws/lidar/" not in base:
        base = f"{base}/ws/lidar/{quote(sensor, safe='')}"
    if profile is None:
        return base
    return f"{base}{'&' if '?' in base else '?'}profile={quote(profile, safe='')}"


def send_parser() -> argparse.ArgumentParser:
    from formats.profiles import PROFILES
    from formats.sources import SCHEMES

    ap = argparse.ArgumentParser(
        prog="movin send", description="Stream a sensor (or a recording) to a MOVIN server's ingest.",
        epilog="SOURCE: " + "; ".join(s.syntax for s in SCHEMES.values()) + " (docs/sensors.md)")
    ap.add_argument("source", metavar="SOURCE", help="what to read, e.g. ros:run.bag, ouster:192.168.1.20, "
                    "sim:CLIP.bvh")
    ap.add_argument("--to", required=True, help="the server, ws://HOST:PORT")
    ap.add_argument("--sensor", required=True, help="sensor name on the server (letters, digits, _ . -)")
    ap.add_argument("--token", default=None, help="the server's MOVIN_TOKEN (default: $MOVIN_TOKEN)")
    ap.add_argument("--profile", default=None, choices=list(PROFILES), help="the sensor's scan pattern "
                    "(formats.profiles), so the server's calibration fits a background for it (default: the "
                    "source's own, sim: its profile; else none, and the server reads it off the frames)")
    ap.add_argument("--frames", type=int, default=0, help="stop after this many frames sent (0: until the "
                    "source ends)")
    ap.add_argument("--report", type=float, default=5.0, help="seconds between rate lines (default 5)")
    return ap


def cmd_send(argv: list[str]) -> int:
    args = send_parser().parse_args(argv)
    from sensors.registry import open_source

    token = args.token if args.token is not None else os.environ.get("MOVIN_TOKEN") or None
    try:
        endpoint = ingest_url(args.to, args.sensor)
    except ValueError as e:
        print(f"movin send: {e}", file=sys.stderr)
        return 2
    if not valid_sensor_name(args.sensor):
        print(f"movin send: --sensor {args.sensor!r} does not match {SENSOR_NAME}", file=sys.stderr)
        return 2
    try:
        source = open_source(args.source)
    except SourceError as e:
        print(f"movin send: {e}", file=sys.stderr)
        return 2
    sender = Sender(source, endpoint, args.sensor, token=token, max_frames=args.frames,
                    report_s=max(args.report, 0.1), profile=args.profile)
    return sender.run()
