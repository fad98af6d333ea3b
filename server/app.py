"""The FastAPI application: ``create_app(settings) -> FastAPI``.

Routes are thin: each one validates its input (pydantic models with bounds, so malformed requests get
4xx), then calls into ``Server`` (the live state: sessions, hub, metrics, calibrations). The errors the
lower layers raise become HTTP statuses here and only here, in one table (``HTTP_STATUS``)::

    CalibrationError (bad document, no floor in view), RecordingError    -> 422
    SessionBusy, InvalidTransition, server.errors.Conflict                -> 409
    server.errors.NotFound (unknown sensor or recording)                  -> 404
    server.errors.Failed                                                  -> 500

Outputs plug into the hub: ``server.viewer``, ``server.recordings`` and ``server.vmc`` each expose
``install(app, hub, settings)``, called here when the module exists. ``app.state.movin`` is the
``Server`` (for outputs that need sessions or calibrations); callbacks appended to
``Server.on_startup`` / ``Server.on_shutdown`` (or ``app.router.on_startup``/``on_shutdown``) run in
the app's lifespan.
"""

from __future__ import annotations

import asyncio
import importlib
import inspect
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from contextlib import asynccontextmanager
from typing import Any, Literal

from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Path, Query, WebSocket
from fastapi.responses import JSONResponse, PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from calibration.calibrator import resolve_profile
from calibration.errors import CalibrationError
from server import ingest, stream, validation
from server.auth import authorize_websocket, require_token
from server.display import DisplayStreams
from server.errors import Conflict, Failed, NotFound
from server.hub import Hub
from server.limits import RequestGuard, body_limits
from server.metrics import Metrics, labels
from server.protocol import PROTOCOL_VERSION, skeleton_message
from server.recorder import RecordingError
from server.session import InvalidTransition, Session, SessionBusy, SessionState
from server.settings import SENSOR_NAME, Settings, valid_sensor_name
from tracker import Estimator, LiveTracker, PoseFilter, SegmenterFactory, load_estimator, make_body_scale, make_smoother
from tracker.upsample import DEFAULT_METHOD, make_forecaster, make_upsampler

log = logging.getLogger(__name__)

VERSION = "0.1.0"
OUTPUT_MODULES = ("server.viewer", "server.recordings", "server.vmc")

HTTP_STATUS: dict[type[Exception], int] = {
    NotFound: 404, Conflict: 409, SessionBusy: 409, InvalidTransition: 409,
    CalibrationError: 422, RecordingError: 422, Failed: 500,
}

EstimatorFactory = Callable[[], tuple[Estimator, PoseFilter | None]]  # () -> (estimator, ik or None)


class Server:
    """Everything live: one per app. Thread-safe where the pipeline threads touch it."""

    def __init__(self, settings: Settings, *, estimator_factory: EstimatorFactory | None = None,
                 segmenter_factory: SegmenterFactory | None = None) -> None:
        self.settings = settings
        self.hub = Hub()
        self.metrics = Metrics()
        from calibration.calibrator import Calibrator

        self.calibrator = Calibrator(settings.calibration_dir)
        self.encode_cache = stream.EncodeCache()
        # the 60 Hz streams (server.display), on the skeleton of the loaded model
        self.display = DisplayStreams(self.hub, factory=lambda: make_upsampler(
            DEFAULT_METHOD, None if self.skeleton is None else self.skeleton.parents))
        self.started = time.time()
        self.on_startup: list[Callable[[], Any]] = []
        self.on_shutdown: list[Callable[[], Any]] = []
        self._estimator_factory = estimator_factory or (lambda: load_estimator(settings.checkpoint))
        self._segmenter_factory = segmenter_factory
        self._spare: list[tuple[Estimator, PoseFilter | None]] = []
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()  # short critical sections only (the event loop takes it)
        self._create_lock = threading.Lock()
        self._clients: Counter[tuple[str, str]] = Counter()
        self.sources: list[Any] = []
        self.skeleton = None
        self.metrics.add_collector(self._gauges)

    # --- model -----------------------------------------------------------------------------------

    def prepare(self) -> None:
        """Load the model once (fails at start-up, not at the first frame) and publish its skeleton."""
        estimator, ik = self._estimator_factory()
        self._spare.append((estimator, ik))
        if self._segmenter_factory is None:
            import calibration.segment  # noqa: F401 - Open3D loads now, not while a first sensor waits
        from model.skeleton import tpose_rotations

        skel = estimator.skeleton
        self.skeleton = skel
        self.calibrator.n_points = int(getattr(getattr(estimator, "cfg", None), "n_points", 256))
        self.hub.set_skeleton_message(skeleton_message(skel.names, skel.parents, skel.offsets,
                                                       tpose_rotations(skel), fps=20))
        make_forecaster(DEFAULT_METHOD)  # the upsampler's weights load now, not when a 60 Hz client comes

    # --- sessions --------------------------------------------------------------------------------

    def session(self, sensor: str) -> Session | None:
        return self._sessions.get(sensor)

    def sessions_list(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def open_session(self, sensor: str) -> Session:
        """The session of ``sensor``, created (with its stored calibration) on first use.

        Creation loads a model instance (seconds for a real checkpoint): it holds ``_create_lock``
        only, never the lock the event loop takes for client counts.
        """
        if not valid_sensor_name(sensor):
            raise ValueError(f"sensor name {sensor!r} does not match {SENSOR_NAME}")
        session = self._sessions.get(sensor)
        if session is not None:
            return session
        with self._create_lock:
            session = self._sessions.get(sensor)
            if session is not None:
                return session
            if len(self._sessions) >= self.settings.max_sensors:
                raise SessionBusy(f"the server already has {len(self._sessions)} sensors "
                                  f"(max_sensors = {self.settings.max_sensors})")
            with self._lock:
                spare = self._spare.pop() if self._spare else None
            estimator, ik = spare if spare is not None else self._estimator_factory()
            smoother = make_smoother(estimator) if self.settings.smoothing else None
            body_scale = make_body_scale(estimator) if self.settings.body_scale else None
            tracker = LiveTracker(estimator, ik=ik, smoother=smoother, segmenter_factory=self._segmenter_factory,
                                  lost_after=self.settings.lost_after, sensor=sensor, body_scale=body_scale)
            session = Session(
                sensor, hub=self.hub, metrics=self.metrics, tracker=tracker, calibrator=self.calibrator,
                queue_size=self.settings.session_queue, recent_frames=self.settings.recent_frames,
                capture_timeout_s=self.settings.capture_timeout_s, calibration=self.calibrator.load(sensor),
            )
            session.start()
            with self._lock:
                self._sessions[sensor] = session
        log.info("session %s opened (%s)", sensor, session.state.value)
        return session

    async def open_for_ingest(self, sensor: str) -> Session:
        session = self._sessions.get(sensor)
        if session is not None:
            return session
        return await run_in_threadpool(self.open_session, sensor)

    def close(self) -> None:
        for source in self.sources:
            source.stop()
        for session in self.sessions_list():
            session.stop()
        self.display.close()

    # --- clients ---------------------------------------------------------------------------------

    def client_opened(self, sensor: str, kind: str) -> None:
        with self._lock:
            self._clients[(sensor, kind)] += 1

    def client_closed(self, sensor: str, kind: str) -> None:
        with self._lock:
            self._clients[(sensor, kind)] -= 1
            if self._clients[(sensor, kind)] <= 0:
                del self._clients[(sensor, kind)]

    def clients(self, sensor: str | None = None) -> dict[str, int]:
        with self._lock:
            items = list(self._clients.items())
        out: Counter[str] = Counter()
        for (s, kind), n in items:
            if sensor is None or s == sensor:
                out[kind] += n
        return dict(out)

    def _gauges(self):
        with self._lock:
            clients = list(self._clients.items())
        for (sensor, kind), n in clients:
            yield "movin_clients", labels(sensor=sensor, kind=kind), n
        for session in self.sessions_list():
            for state in SessionState:
                yield ("movin_session_state", labels(sensor=session.sensor, state=state.value),
                       1.0 if session.state == state else 0.0)
            yield "movin_session_queue_depth", labels(sensor=session.sensor), session.queue_depth()
        yield "movin_uptime_seconds", (), time.time() - self.started

    def describe(self, session: Session) -> dict[str, Any]:
        info = session.describe()
        info["clients"] = self.clients(session.sensor)
        return info


# --- request and response models -----------------------------------------------------------------

SensorName = Path(..., pattern=SENSOR_NAME, description="Sensor name: letters, digits, _ . - (1-64)")


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    protocol: int
    uptime_s: float
    sensors: int


class SensorInfo(BaseModel):
    model_config = ConfigDict(extra="allow")
    sensor: str
    state: str
    calibrated: bool
    stale: bool = Field(False, description="The sensor sent frames, then none for more than 2 s.")


class GroundRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    frames: int = Field(10, ge=1, le=200, description="How many of the most recent frames to use.")
    distance_threshold: float = Field(0.03, gt=0.0, le=0.5, description="RANSAC inlier distance, metres.")
    ransac_n: int = Field(3, ge=3, le=10)
    num_iterations: int = Field(500, ge=1, le=10000)


class BackgroundRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    frames: int = Field(20, ge=1, le=400, description="How many of the next frames to capture.")
    kind: Literal["auto", "beam", "voxel", "spherical"] = Field(
        "auto", description="Background model: auto picks the per-beam one for the ML-X grid, spherical bins "
                            "for any other pattern (docs/server.md, Calibration).")
    ground: bool = Field(False, description="Also estimate the ground from the same frames.")
    wait: bool = Field(True, description="Answer when the capture is done (up to timeout_s).")
    timeout_s: float = Field(30.0, ge=0.0, le=120.0)


class CaptureStatus(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: str
    sensor: str
    status: Literal["capturing", "fitting", "done", "failed", "cancelled"]
    frames: int
    captured: int


class CalibrationSummary(BaseModel):
    model_config = ConfigDict(extra="allow")
    sensor: str
    state: str
    calibrated: bool


def _defaults(model: type[BaseModel]) -> Callable[[], Any]:
    """Body(default_factory=...) for a request model whose every field has a default (no body = defaults)."""
    return lambda: model.model_validate({})


def _summary(server: Server, sensor: str, calibration: Any) -> dict[str, Any]:
    session = server.session(sensor)
    out: dict[str, Any] = {
        "sensor": sensor,
        "state": session.state.value if session is not None else
        (SessionState.UNCALIBRATED.value if calibration is None else "offline"),
        "calibrated": calibration is not None,
    }
    if calibration is not None:
        g = calibration.ground
        out["ground"] = None if g is None else {
            "height": g.height, "pitch": g.pitch, "roll": g.roll, "n_inliers": g.n_inliers, "rms": g.rms}
        bg = calibration.background
        out["background"] = None if bg is None else {"kind": str(bg.to_arrays()["kind"])}
        out["created"] = calibration.created
    return out


# --- the app -------------------------------------------------------------------------------------

def create_app(settings: Settings | None = None, *, estimator_factory: EstimatorFactory | None = None,
               segmenter_factory: SegmenterFactory | None = None, sources: list[Any] | None = None) -> FastAPI:
    """The MOVIN server app. ``estimator_factory`` and ``segmenter_factory`` exist for tests;
    production uses the shipped model (``Settings.checkpoint``) and ``calibration.segment``.
    ``sources`` are started with the app (see ``server.sources``)."""
    settings = settings or Settings()
    server = Server(settings, estimator_factory=estimator_factory, segmenter_factory=segmenter_factory)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if server.skeleton is None:
            await run_in_threadpool(server.prepare)
        for source in sources or ():
            session = await run_in_threadpool(server.open_session, source.sensor)
            source.start(session)
            server.sources.append(source)
        for callback in [*server.on_startup, *app.router.on_startup]:
            await _call(callback)
        try:
            yield
        finally:
            for callback in [*server.on_shutdown, *app.router.on_shutdown]:
                try:
                    await _call(callback)
                except Exception:  # noqa: BLE001 - shutdown goes on
                    log.exception("shutdown callback %r failed", callback)
            await run_in_threadpool(server.close)

    app = FastAPI(title="MOVIN", version=VERSION, lifespan=lifespan,
                  description="Real-time markerless motion capture from one LiDAR. WebSockets: "
                              "`/ws/lidar/{sensor}` (ingest), `/ws/pose/{sensor}?format=json|binary` "
                              "(pose stream); see docs/protocol.md.")
    app.state.settings = settings
    app.state.movin = server
    app.state.hub = server.hub
    # The token and the body size are checked before a route reads the body (server.limits).
    app.add_middleware(RequestGuard, token=settings.token, max_body_bytes=settings.max_body_bytes,
                       limits=body_limits(settings))
    validation.install(app)
    for error, status in HTTP_STATUS.items():
        app.add_exception_handler(error, _status_handler(status))
    app.include_router(_api(server))
    _websockets(app, server)
    _install_outputs(app, server)
    return app


def _status_handler(status: int) -> Callable[[Any, Exception], Any]:
    async def handler(request: Any, error: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(error)}, status_code=status)

    return handler


async def _call(callback: Callable[[], Any]) -> None:
    result = callback()
    if inspect.isawaitable(result):
        await result


def _install_outputs(app: FastAPI, server: Server) -> None:
    for name in OUTPUT_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:
                raise
            continue
        install = getattr(module, "install", None)
        if install is None:
            continue
        installed = install(app, server.hub, server.settings)
        close = getattr(installed, "close", None)
        if callable(close):
            server.on_shutdown.append(close)


def _api(server: Server) -> APIRouter:
    router = APIRouter(prefix="/api")

    def get_session(sensor: str) -> Session:
        session = server.session(sensor)
        if session is None:
            raise HTTPException(404, f"sensor {sensor!r} is not connected")
        return session

    @router.get("/health", response_model=Health, tags=["server"])
    def health() -> dict[str, Any]:
        return {"status": "ok", "version": VERSION, "protocol": PROTOCOL_VERSION,
                "uptime_s": round(time.time() - server.started, 3), "sensors": len(server.sessions_list())}

    @router.get("/sensors", response_model=list[SensorInfo], tags=["sensors"])
    def sensors() -> list[dict[str, Any]]:
        return [server.describe(s) for s in server.sessions_list()]

    @router.get("/sensors/{sensor}", response_model=SensorInfo, tags=["sensors"],
                responses={404: {"description": "Sensor not connected"}})
    def sensor_info(sensor: str = SensorName) -> dict[str, Any]:
        return server.describe(get_session(sensor))

    @router.get("/sensors/{sensor}/calibration", tags=["calibration"],
                responses={404: {"description": "No calibration"}})
    def get_calibration(sensor: str = SensorName,
                        background: bool = Query(True, description="Inline the background arrays.")
                        ) -> dict[str, Any]:
        session = server.session(sensor)
        calibration = session.calibration if session is not None else server.calibrator.load(sensor)
        if calibration is None:
            raise HTTPException(404, f"sensor {sensor!r} has no calibration")
        return calibration.to_dict(inline_background=background)

    @router.put("/sensors/{sensor}/calibration", response_model=CalibrationSummary, tags=["calibration"],
                dependencies=[Depends(require_token)],
                responses={409: {"description": "Capture running"}, 422: {"description": "Invalid document"}})
    def put_calibration(sensor: str = SensorName, document: dict[str, Any] = Body(...)) -> dict[str, Any]:
        calibration = server.calibrator.from_document(sensor, document)
        session = server.session(sensor)
        if session is not None:
            _busy_guard(session)
        server.calibrator.save(sensor, calibration)
        if session is not None:
            session.set_calibration(calibration)
        return _summary(server, sensor, calibration)

    @router.delete("/sensors/{sensor}/calibration", status_code=204, tags=["calibration"],
                   dependencies=[Depends(require_token)],
                   responses={404: {"description": "No calibration"}, 409: {"description": "Capture running"}})
    def delete_calibration(sensor: str = SensorName) -> None:
        session = server.session(sensor)
        if session is not None:
            _busy_guard(session)
        existed = server.calibrator.delete(sensor)
        if session is not None:
            existed = existed or session.calibration is not None
            session.set_calibration(None)
        if not existed:
            raise HTTPException(404, f"sensor {sensor!r} has no calibration")

    @router.post("/sensors/{sensor}/calibration/ground", response_model=CalibrationSummary,
                 tags=["calibration"], dependencies=[Depends(require_token)],
                 responses={404: {"description": "Sensor not connected"}, 409: {"description": "No frames"},
                            422: {"description": "No floor in view"}})
    async def estimate_ground(
        sensor: str = SensorName, request: GroundRequest = Body(default_factory=_defaults(GroundRequest)),
    ) -> dict[str, Any]:
        session = get_session(sensor)
        frames = session.recent_frames(request.frames)
        if not frames:
            raise HTTPException(409, f"sensor {sensor!r} has sent no frames yet")
        _busy_guard(session)
        params = request.model_dump(exclude={"frames"})
        calibration = await run_in_threadpool(server.calibrator.fit, sensor, frames, base=session.calibration,
                                              ground=True, background=False, profile=session.profile, **params)
        session.set_calibration(calibration)
        return _summary(server, sensor, calibration)

    @router.post("/sensors/{sensor}/calibration/background", tags=["calibration"],
                 dependencies=[Depends(require_token)],
                 responses={200: {"description": "Capture done", "model": CaptureStatus},
                            202: {"description": "Capture still running", "model": CaptureStatus},
                            404: {"description": "Sensor not connected"},
                            409: {"description": "Capture already running or no ground yet"},
                            422: {"description": "Capture failed"}})
    async def capture_background(sensor: str = SensorName,
                                 request: BackgroundRequest = Body(default_factory=_defaults(BackgroundRequest))):
        session = get_session(sensor)
        job = session.start_capture(request.frames, ground=request.ground, background=True,
                                    params={"kind": request.kind})
        if request.wait:
            deadline = time.monotonic() + request.timeout_s
            while not job.done.is_set() and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
        info = job.describe()
        if job.status == "failed":
            raise HTTPException(422, f"background capture failed: {job.error}")
        if job.status == "done":
            info["calibration"] = _summary(server, sensor, session.calibration)
            return info
        return JSONResponse(info, status_code=202)

    @router.get("/sensors/{sensor}/calibration/background", response_model=CaptureStatus,
                tags=["calibration"], responses={404: {"description": "No capture yet"}})
    def capture_status(sensor: str = SensorName) -> dict[str, Any]:
        job = get_session(sensor).last_job()
        if job is None:
            raise HTTPException(404, f"sensor {sensor!r} has no background capture")
        return job.describe()

    @router.get("/metrics", response_class=PlainTextResponse, tags=["server"])
    def metrics() -> PlainTextResponse:
        return PlainTextResponse(server.metrics.render(), media_type="text/plain; version=0.0.4")

    return router


def _busy_guard(session: Session) -> None:
    job = session.last_job()
    if job is not None and job.status in ("capturing", "fitting"):
        raise HTTPException(409, f"sensor {session.sensor!r}: a calibration capture ({job.id}) is running")



def _websockets(app: FastAPI, server: Server) -> None:
    @app.websocket("/ws/lidar/{sensor}")
    async def lidar(websocket: WebSocket, sensor: str) -> None:
        if not await authorize_websocket(websocket):
            return
        await websocket.accept()
        if not valid_sensor_name(sensor):
            await ingest.send_error(websocket, f"sensor name {sensor!r} does not match {SENSOR_NAME}")
            await websocket.close(code=1008)
            return
        profile = websocket.query_params.get("profile")
        try:
            resolve_profile(profile)
        except CalibrationError as e:
            await ingest.send_error(websocket, f"query parameter 'profile': {e}")
            await websocket.close(code=1008)
            return
        await ingest.run_ingest(websocket, server, sensor, profile=profile)

    @app.websocket("/ws/pose/{sensor}")
    async def pose(websocket: WebSocket, sensor: str) -> None:
        fmt = websocket.query_params.get("format", "json")
        await websocket.accept()
        if fmt not in stream.FORMATS:
            await ingest.send_error(websocket, f"unknown format {fmt!r} (expected one of {list(stream.FORMATS)})")
            await websocket.close(code=stream.CLOSE_UNSUPPORTED)
            return
        if not valid_sensor_name(sensor):
            await ingest.send_error(websocket, f"sensor name {sensor!r} does not match {SENSOR_NAME}")
            await websocket.close(code=1008)
            return
        try:
            rate = stream.parse_rate(websocket.query_params.get("rate"))
        except ValueError as e:
            await ingest.send_error(websocket, str(e))
            await websocket.close(code=1008)
            return
        await stream.run_pose_stream(websocket, server, sensor, fmt, rate)
