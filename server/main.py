"""``movin serve`` and ``movin demo``: settings, the app, uvicorn.

SIGINT (Ctrl-C) and SIGTERM stop the server gracefully, connections open or not: WebSocket clients
get close 1012 (going away), running recordings are finished, and the process exits 0 with one log
line and no traceback; after ``SHUTDOWN_GRACE_S`` the connections still open are dropped. A second
Ctrl-C stops at once.

``ServerThread`` runs the same app on a background thread (port 0 picks a free port); the tests
and ``scripts/bench_server.py`` use it to talk to a real uvicorn over loopback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
import time
import webbrowser
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import uvicorn

from server.settings import Settings, resolve

log = logging.getLogger("movin")

DEMO_SENSOR = "demo"
SHUTDOWN_GRACE_S = 5  # how long open connections may take to close at shutdown


def _common_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000; 0 picks a free one)")
    parser.add_argument("--checkpoint", help="model checkpoint (default: the shipped weights)")
    parser.add_argument("--config", help="settings file (TOML or JSON; keys as in server.settings.Settings)")
    parser.add_argument("--data-dir", dest="data_dir", help="calibrations and recordings "
                        "(default $MOVIN_DATA_DIR or ~/.local/share/movin)")
    parser.add_argument("--vmc", metavar="HOST:PORT", help="also send the poses as VMC/OSC (port 39539 by default)")
    parser.add_argument("--vmc-rate", dest="vmc_rate", type=int, choices=(20, 60),
                        help="VMC frames a second: 20 (one per sensor frame, the default) or 60 (the upsampled "
                        "display-rate stream, docs/vmc.md)")
    parser.add_argument("--log-level", dest="log_level", choices=["debug", "info", "warning", "error"])
    parser.add_argument("--no-smoothing", dest="smoothing", action="store_const", const=False,
                        help="stream the model's raw poses (no One Euro filter before the IK)")
    parser.add_argument("--no-body-scale", dest="body_scale", action="store_const", const=False,
                        help="keep the network's body size (do not size it to the person's cloud)")


def serve_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="movin serve", description="Run the live MOVIN server.")
    _common_args(parser)
    parser.add_argument("--source", help="none (default: sensors connect to /ws/lidar/NAME), sim:CLIP.bvh "
                        "(the virtual LiDAR), replay:SESSION.npz or a sensor SOURCE such as ros:BAG, "
                        "ouster:HOST (docs/sensors.md)")
    parser.add_argument("--sensor", dest="source_sensor", help="sensor name the --source feeds (default sim)")
    return parser


def demo_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="movin demo", description="The server with the virtual LiDAR playing the bundled demo clip "
        "in a loop as sensor 'demo', calibrated from empty-room frames at start.")
    _common_args(parser)
    parser.add_argument("--clip", help="BVH clip to play instead of the bundled one")
    parser.add_argument("--no-browser", action="store_true", help="do not open the viewer in a browser")
    return parser


def demo_clip() -> Path:
    """The bundled demo clip (``sim.assets.demo_clip_path()``)."""
    from sim.assets import demo_clip_path

    return demo_clip_path()


def _setup(settings: Settings) -> None:
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # The GIL is handed between threads every 5 ms by default: a frame ready on the event loop could
    # wait that long for the session thread, and a pose for the loop. 1 ms keeps the hand-offs short.
    sys.setswitchinterval(0.001)
    try:
        import torch

        torch.set_num_threads(settings.torch_threads)
    except ImportError:
        pass


def uvicorn_config(app: Any, settings: Settings, **overrides: Any) -> uvicorn.Config:
    from server.limits import guarded_http_protocol, guarded_ws_protocol

    options: dict[str, Any] = dict(
        host=settings.host, port=settings.port, log_level=settings.log_level, lifespan="on",
        ws_max_size=settings.max_message_bytes, ws_per_message_deflate=False, access_log=False,
        # server.limits: a connection cap and a deadline for incomplete requests; pings close a
        # WebSocket client that stops reading; at most 4 whole messages wait per connection.
        http=guarded_http_protocol(settings.max_connections, settings.request_timeout_s),
        ws_ping_interval=settings.client_timeout_s, ws_ping_timeout=settings.client_timeout_s, ws_max_queue=4,
        # A message over ws_max_size closes with 1009 that reaches the client (server.limits).
        ws=guarded_ws_protocol(), timeout_graceful_shutdown=SHUTDOWN_GRACE_S,
    )
    options.update(overrides)
    return uvicorn.Config(app, **options)


class _Server(uvicorn.Server):
    """uvicorn.Server that reports the bound address once it listens."""

    def __init__(self, config: uvicorn.Config, on_ready: Callable[[str, int], None] | None = None) -> None:
        super().__init__(config)
        self._on_ready = on_ready
        self.bound: tuple[str, int] | None = None

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        """uvicorn's, without raising the signal again once the server has shut down (which, for
        SIGINT, ended every clean shutdown in a KeyboardInterrupt traceback)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        handled = (signal.SIGINT, signal.SIGTERM)
        original = {sig: signal.signal(sig, self.handle_exit) for sig in handled}
        try:
            yield
        finally:
            for sig, handler in original.items():
                signal.signal(sig, handler)
        if self._captured_signals:  # uvicorn's logger: configured by uvicorn, shown at info
            logging.getLogger("uvicorn.error").info("stopped by %s", signal.Signals(self._captured_signals[0]).name)

    async def startup(self, sockets=None) -> None:
        await super().startup(sockets)
        if self.servers and self.servers[0].sockets:
            host, port = self.servers[0].sockets[0].getsockname()[:2]
            self.bound = (host, port)
            if self._on_ready is not None:
                self._on_ready(host, port)


def build_app(settings: Settings, *, auto_calibrate: str = "if-needed", **app_kwargs: Any):
    from server.app import create_app
    from server.sources import make_source

    source = make_source(settings.source, settings.source_sensor, auto_calibrate=auto_calibrate)
    return create_app(settings, sources=[source] if source is not None else [], **app_kwargs)


def _run(settings: Settings, *, auto_calibrate: str, open_browser: bool, banner: str) -> int:
    _setup(settings)
    if settings.host not in ("127.0.0.1", "localhost", "::1") and settings.token is None:
        log.warning("listening on %s without MOVIN_TOKEN: anyone on the network can send frames and change "
                    "calibrations", settings.host)
    try:
        app = build_app(settings, auto_calibrate=auto_calibrate)
    except (ValueError, FileNotFoundError) as e:
        print(f"movin: {e}", file=sys.stderr)
        return 2
    try:
        app.state.movin.prepare()  # load the model before listening: a bad checkpoint fails here, clearly
    except Exception as e:  # noqa: BLE001 - any load failure ends start-up with its message
        print(f"movin: cannot load the model: {e}", file=sys.stderr)
        return 2

    def ready(host: str, port: int) -> None:
        url = f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}/"
        print(f"{banner}\n  viewer:  {url}\n  API:     {url}docs\n  poses:   "
              f"ws://{url[7:]}ws/pose/{{sensor}}\n  ingest:  ws://{url[7:]}ws/lidar/{{sensor}}", flush=True)
        if open_browser:
            threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()

    server = _Server(uvicorn_config(app, settings), on_ready=ready)
    try:
        server.run()
    except KeyboardInterrupt:  # a Ctrl-C that arrived before uvicorn's handlers were installed
        return 130
    return 0 if server.started else 1


def cmd_serve(argv: list[str]) -> int:
    args = serve_parser().parse_args(argv)
    try:
        settings = resolve(**vars(args))
    except ValueError as e:
        print(f"movin serve: {e}", file=sys.stderr)
        return 2
    return _run(settings, auto_calibrate="if-needed", open_browser=False, banner="MOVIN server running")


def cmd_demo(argv: list[str]) -> int:
    args = vars(demo_parser().parse_args(argv))
    no_browser = args.pop("no_browser")
    clip = args.pop("clip")
    try:
        clip_path = Path(clip) if clip else demo_clip()
        settings = resolve(**args, source=f"sim:{clip_path}", source_sensor=DEMO_SENSOR)
    except (ValueError, FileNotFoundError) as e:
        print(f"movin demo: {e}", file=sys.stderr)
        return 2
    return _run(settings, auto_calibrate="always", open_browser=not no_browser,
                banner=f"MOVIN demo: the virtual LiDAR plays {clip_path.name} as sensor '{DEMO_SENSOR}'")


class ServerThread:
    """A real uvicorn serving ``app`` on a thread, for tests and benchmarks::

        with ServerThread(app, settings) as srv:   # settings.port 0: a free port
            httpx.get(srv.url + "/api/health")
    """

    def __init__(self, app: Any, settings: Settings | None = None, *, startup_timeout: float = 60.0,
                 **overrides: Any) -> None:
        settings = settings or app.state.settings
        overrides.setdefault("port", 0)
        overrides.setdefault("log_level", "warning")
        self._server = _Server(uvicorn_config(app, settings, **overrides))
        self._timeout = startup_timeout
        self._thread = threading.Thread(target=self._server.run, name="uvicorn", daemon=True)
        self.app = app

    def start(self) -> ServerThread:
        self._thread.start()
        deadline = time.monotonic() + self._timeout
        while self._server.bound is None:
            if not self._thread.is_alive():
                raise RuntimeError("ServerThread: uvicorn exited during start-up (see its log)")
            if time.monotonic() > deadline:
                raise RuntimeError(f"ServerThread: not listening after {self._timeout} s")
            time.sleep(0.02)
        return self

    @property
    def port(self) -> int:
        assert self._server.bound is not None
        return self._server.bound[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def connections(self) -> int:
        """TCP connections the server holds open now (HTTP and WebSocket together)."""
        return len(self._server.server_state.connections)

    def stop(self, timeout: float = 10.0) -> None:
        self._server.should_exit = True
        self._thread.join(timeout)

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
