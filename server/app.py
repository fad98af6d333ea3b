"""The FastAPI application: ``create_app(settings) -> FastAPI``.

Routes are thin: each one validates its input (pydantic models with bounds, so malformed requests get
4xx), then calls into ``Server`` (the live state: sessions, hub, metrics, calibrations). The errors the
lower layers raise become HTTP statuses here and only here, in one table (``HTTP_STATUS``)::

    CalibrationError (bad document, no floor in view), RecordingError    -> 422
    SessionBusy, InvalidTransition, server.errors.Conflict                -> 409
    server.errors.NotFound (unknown sensor or recording)                  -> 404
    server.errors.InsufficientStorage (data disk full)                     -> 507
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

from calibration.errors import CalibrationError
from calibration.policy import resolve_profile
from formats.protocol import PROTOCOL_VERSION, SENSOR_NAME, skeleton_message, valid_sensor_name
from formats.recording import RecordingError, describe_error
from server import ingest, storage, stream, validation
from server.auth import authorize_websocket, require_token
from server.display import DisplayStreams
from server.errors import Conflict, Failed, InsufficientStorage, NotFound, storage_error
from server.hub import Hub
from server.limits import RequestGuard, body_limits
from server.metrics import Metrics, labels
from server.session import CaptureState, InvalidTransition, Session, SessionBusy, SessionState
from server.settings import Settings
from tracker import Estimator, LiveTracker, PoseFilter, SegmenterFactory, load_estimator, make_body_scale, make_smoother
from tracker.upsample import DEFAULT_METHOD, make_forecaster, make_upsampler

log = logging.getLogger(__name__)

VERSION = "0.1.0"
OUTPUT_MODULES = ("server.viewer", "server.recordings", "server.vmc")

HTTP_STATUS: dict[type[Exception], int] = {
    NotFound: 404, Conflict: 409, SessionBusy: 409, InvalidTransition: 409,
    CalibrationError: 422, RecordingError: 422, InsufficientStorage: 507, Failed: 500,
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
        self.free_bytes: Callable[[Any], int] = storage.free_bytes  # the data disk (tests give a fake)
        self.busy: list[Callable[[str], bool]] = []  # sensor -> True while an output needs its session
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
                                  lost_after=self.settings.lost_after, sensor=sensor, body_scale=body_scale,
                                  max_people=self.settings.max_people)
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

    def idle_sessions(self, now: float | None = None) -> list[Session]:
        """Take out the sessions of departed sensors: no driver connected, no frame, no capture and
        no output needing them for ``session_idle_s``. Their calibrations stay on disk, loaded again
        when the sensor comes back. Runs on the event loop, where ingest takes a session and claims
        it without yielding in between, so a sensor that reconnects gets a live session or a new
        one, never an evicted one. The caller stops what it gets (``retire``)."""
        now = time.time() if now is None else now
        if not self._create_lock.acquire(blocking=False):
            return []  # a session is being created (seconds): next round
        try:
            out = []
            for session in self.sessions_list():
                job = session.last_job()
                if (session.source not in (None, "websocket") or session.ingest_owner is not None
                        or (job is not None and job.status.running)
                        or now - session.active_at() < self.settings.session_idle_s
                        or any(busy(session.sensor) for busy in self.busy)):
                    continue
                with self._lock:
                    self._sessions.pop(session.sensor, None)
                out.append(session)
            return out
        finally:
            self._create_lock.release()

    def retire(self, session: Session) -> None:
        """Stop an evicted session and keep its model instance for the next sensor (one spare)."""
        session.stop()
        estimator, ik = session.tracker.estimator, session.tracker.ik
        for part in (estimator, ik):
            reset = getattr(part, "reset", None)
            if callable(reset):
                reset()
        with self._lock:
            if not self._spare:
                self._spare.append((estimator, ik))
        sensor = session.sensor
        del session, estimator, ik
        _give_memory_back()
        self.metrics.inc("movin_sessions_evicted_total")
        log.info("session %s closed: no frames for %g s (its calibration stays on disk)", sensor,
                 self.settings.session_idle_s)

    def disk(self) -> dict[str, Any]:
        """The data disk's free space and the warning of ``/api/health``."""
        data_dir = str(self.settings.data_dir)
        try:
            free = int(self.free_bytes(self.settings.data_dir))
        except OSError as e:
            return {"data_dir": data_dir, "free_bytes": None,
                    "warning": f"cannot read the free space of {data_dir}: {describe_error(e)}"}
        warning = None
        if free < self.settings.low_space_bytes:
            warning = (f"low disk space: {storage.human_bytes(free)} free in {data_dir} (warned below "
                       f"{storage.human_bytes(self.settings.low_space_bytes)}); recordings do not start below "
                       f"{storage.human_bytes(self.settings.min_free_bytes)}")
        return {"data_dir": data_dir, "free_bytes": free, "warning": warning}

    def not_saved(self, sensor: str, error: OSError, session: Session | None) -> Exception:
        """The error of a calibration that could not be written: what, why, and what is in force."""
        previous = (session.calibration if session is not None else self.calibrator.load(sensor)) is not None
        keeps = "its previous calibration stays in force" if previous else "the sensor stays uncalibrated"
        log.error("calibration of %s could not be saved in %s: %s", sensor, self.calibrator.directory,
                  describe_error(error))
        return storage_error(f"the calibration of {sensor!r} could not be saved in {self.calibrator.directory}; "
                             f"it is not in force ({keeps})", error,
                             free=f"{storage.human_bytes(self._free_or_zero())} free")

    def _free_or_zero(self) -> int:
        try:
            return int(self.free_bytes(self.settings.data_dir))
        except OSError:
            return 0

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
        free = self.disk()["free_bytes"]
        if free is not None:
            yield "movin_data_free_bytes", (), free

    def describe(self, session: Session) -> dict[str, Any]:
        info = session.describe()
        info["clients"] = self.clients(session.sensor)
        return info


def _give_memory_back() -> None:
    """Return the freed heap to the system (glibc keeps it otherwise, and the server's RSS would
    only grow as sensors come and go); nothing where there is no glibc."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


# --- request and response models -----------------------------------------------------------------

SensorName = Path(..., pattern=SENSOR_NAME, description="Sensor name: letters, digits, _ . - (1-64)")


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    protocol: int
    uptime_s: float
    sensors: int
    data_dir: str
    free_bytes: int | None = Field(None, description="Free bytes on the data directory's filesystem.")
    warnings: list[str] = Field(default_factory=list, description="What needs attention before it fails: "
                                "low disk space (below low_space_bytes).")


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
    status: CaptureState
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
        evictor = asyncio.ensure_future(_evict_idle_sessions(server))
        try:
            yield
        finally:
            evictor.cancel()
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
    # So is the Origin of a browser page on another site (server.limits; docs/server.md, Security).
    app.add_middleware(RequestGuard, token=settings.token, max_body_bytes=settings.max_body_bytes,
                       limits=body_limits(settings), allowed_origins=settings.allowed_origins,
                       metrics=server.metrics)
    validation.install(app)
    for error, status in HTTP_STATUS.items():
        app.add_exception_handler(error, _status_handler(status))
    app.include_router(_api(server))
    _websockets(app, server)
    _install_outputs(app, server)
    _head_routes(app)
    return app


def _head_routes(app: FastAPI) -> None:
    """``HEAD`` on every ``GET`` route (uvicorn sends the headers only; a file is not read), kept out
    of the OpenAPI document: FastAPI routes answer only the methods they declare, so a monitor's
    ``HEAD /api/health`` got 405."""
    import warnings

    from fastapi.routing import APIRoute

    def routes(items: list[Any]):
        for route in items:
            if isinstance(route, APIRoute):
                yield route
            elif hasattr(route, "original_router"):  # an included router (FastAPI keeps it nested)
                yield from routes(route.original_router.routes)

    for route in routes(app.router.routes):
        if "GET" in route.methods:
            route.methods.add("HEAD")
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            with warnings.catch_warnings():  # HEAD shares the GET's operation id; dropped below
                warnings.filterwarnings("ignore", message="Duplicate Operation ID")
                schema = generate()
            for operations in schema.get("paths", {}).values():
                operations.pop("head", None)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


async def _evict_idle_sessions(server: Server) -> None:
    """Every so often (a quarter of ``session_idle_s``, 0.5 to 30 s), close departed sensors' sessions."""
    period = min(max(server.settings.session_idle_s / 4, 0.5), 30.0)
    while True:
        await asyncio.sleep(period)
        for session in server.idle_sessions():
            await run_in_threadpool(server.retire, session)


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
        disk = server.disk()
        return {"status": "ok", "version": VERSION, "protocol": PROTOCOL_VERSION,
                "uptime_s": round(time.time() - server.started, 3), "sensors": len(server.sessions_list()),
                "data_dir": disk["data_dir"], "free_bytes": disk["free_bytes"],
                "warnings": [disk["warning"]] if disk["warning"] else []}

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
        try:
            server.calibrator.save(sensor, calibration)
        except OSError as e:
            raise server.not_saved(sensor, e, session) from None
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
                            422: {"description": "No floor in view"},
                            507: {"description": "Data disk full: not saved, not in force"}})
    async def estimate_ground(
        sensor: str = SensorName, request: GroundRequest = Body(default_factory=_defaults(GroundRequest)),
    ) -> dict[str, Any]:
        session = get_session(sensor)
        frames = session.recent_frames(request.frames)
        if not frames:
            raise HTTPException(409, f"sensor {sensor!r} has sent no frames yet")
        _busy_guard(session)
        params = request.model_dump(exclude={"frames"})
        try:
            calibration = await run_in_threadpool(server.calibrator.fit, sensor, frames, base=session.calibration,
                                                  ground=True, background=False, profile=session.profile, **params)
        except OSError as e:  # fitted, but not saved: not applied either
            raise server.not_saved(sensor, e, session) from None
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
        if job.status == CaptureState.FAILED:
            raise HTTPException(507 if job.no_space else 422, f"background capture failed: {job.error}")
        if job.status == CaptureState.DONE:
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
    if job is not None and job.status.running:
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
            version = stream.parse_version(websocket.query_params.get("v"), rate)
        except ValueError as e:
            await ingest.send_error(websocket, str(e))
            await websocket.close(code=1008)
            return
        await stream.run_pose_stream(websocket, server, sensor, fmt, rate, version)
