"""REST for recordings: start, stop, list, download (BVH export, raw MCAP), delete.

- ``POST /api/sensors/{sensor}/recordings`` starts recording a connected sensor (201; 409 if it is
  already recording, 404 if it is not connected, 507 when the data disk has less than
  ``min_free_bytes`` free: the answer names the folder and the free space);
- ``POST /api/sensors/{sensor}/recordings/stop`` stops it and finishes the file (200; 409 if idle);
- ``GET /api/recordings`` lists every recording, newest first, the running ones included;
- ``GET /api/recordings/{id}.bvh`` exports the motion as BVH (20 Hz, centimetres, the Bandai joint
  names); a running recording exports what has been flushed so far;
- ``GET /api/recordings/{id}.mcap`` the raw file (opens in Foxglove);
- ``DELETE /api/recordings/{id}``.

Writes (start, stop, delete) need the server token when one is set. ``Recordings`` raises the
domain errors of ``server.errors`` (and ``RecordingError`` for a file it cannot export); the app
maps them to HTTP statuses. Files live in
``Settings.recordings_dir`` as ``{id}.mcap`` (see ``formats.recording`` for the layout); a BVH
export is cached beside it as ``{id}.bvh``. Files a killed server left torn are repaired in the
background at start-up, and are listed and exported meanwhile all the same.

Every recording has a ``state``: ``recording``, ``complete``, ``failed`` (a write failed: disk full,
I/O error; ``error`` says why, the recording has stopped and the sensor may record again once there
is room) or ``incomplete`` (a file a killed server left torn). A failure is counted in
``movin_recording_failures_total`` and stays listed (from memory, when it left no file) until the
recording is deleted or the server restarts.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict
from starlette.concurrency import run_in_threadpool

from formats.protocol import SENSOR_NAME
from formats.recording import (
    Recorder,
    RecordingError,
    RecordingState,
    describe_error,
    is_complete,
    read_recording,
    repair_recording,
)
from server.auth import require_token
from server.errors import Conflict, Failed, InsufficientStorage, NotFound, storage_error
from server.export import export_bvh
from server.metrics import labels
from server.storage import free_bytes, human_bytes

log = logging.getLogger(__name__)

RECORDING_ID = r"^[A-Za-z0-9_.-]{1,100}$"
_ID_RE = re.compile(RECORDING_ID)
SensorName = PathParam(..., pattern=SENSOR_NAME, description="Sensor name: letters, digits, _ . - (1-64)")
RecordingId = PathParam(..., pattern=RECORDING_ID, description="Recording id, as listed by GET /api/recordings")


class RecordingInfo(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: str
    sensor: str
    started: str
    state: str = "complete"
    error: str | None = None
    active: bool
    complete: bool
    frames: int
    poses: int
    duration_s: float
    bytes: int
    bvh: str
    mcap: str


class Recordings:
    """The recordings directory and the recorders running now (at most one per sensor).

    ``free_bytes(path)`` measures the disk (tests give a fake) and ``open_file(path)`` creates a
    recording's file (tests give one that fails like a full disk); ``min_free_bytes``: below it a
    recording does not start."""

    def __init__(self, directory: Path, hub: Any, server: Any = None, *, min_free_bytes: int = 64 * 1024 * 1024,
                 free_bytes: Callable[[Path], int] = free_bytes, metrics: Any = None) -> None:
        self.dir = Path(directory)
        self.hub = hub
        self.server = server  # server.app.Server: sessions and their calibrations (None in tests)
        self.min_free_bytes = int(min_free_bytes)
        self.free_bytes = free_bytes
        self.metrics = metrics
        self.open_file: Callable[[Path], Any] | None = None  # None: the recorder's own (exclusive create)
        self._lock = threading.Lock()
        self._active: dict[str, tuple[str, Recorder, Any]] = {}  # sensor -> (id, recorder, subscription)
        self._failed: dict[str, Recorder] = {}  # id -> the recorder of a recording that failed
        self._info_cache: dict[str, tuple[tuple[float, int], dict[str, Any]]] = {}

    # --- start / stop ------------------------------------------------------------------------------

    def _new_id(self, sensor: str) -> str:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        rid, n = f"{sensor}-{stamp}", 1
        while (self.dir / f"{rid}.mcap").exists():
            n += 1
            rid = f"{sensor}-{stamp}-{n}"
        return rid

    def start(self, sensor: str) -> dict[str, Any]:
        session = None if self.server is None else self.server.session(sensor)
        if self.server is not None and session is None:
            raise NotFound(f"sensor {sensor!r} is not connected")
        try:
            skeleton = self.hub.skeleton_message()
        except RuntimeError:
            skeleton = None
        with self._lock:
            if sensor in self._active:
                raise Conflict(f"sensor {sensor!r} is already recording ({self._active[sensor][0]})")
            free = self.free_bytes(self.dir)
            if free < self.min_free_bytes:
                raise InsufficientStorage(
                    f"no room to record in {self.dir}: {human_bytes(free)} free, a recording needs at least "
                    f"{human_bytes(self.min_free_bytes)} (min_free_bytes)")
            rid = self._new_id(sensor)
            extra = {} if self.open_file is None else {"open_file": self.open_file}
            try:
                self.dir.mkdir(parents=True, exist_ok=True)
                recorder = Recorder(self.dir / f"{rid}.mcap", sensor, skeleton=skeleton,
                                    calibration=None if session is None else session.calibration,
                                    on_failure=self._failed_while_writing, **extra)
            except OSError as e:
                log.error("recording %s could not start in %s: %s", rid, self.dir, describe_error(e))
                raise storage_error(f"cannot start recording {rid} in {self.dir}", e,
                                    free=f"{human_bytes(self._free_or_zero())} free") from None
            handle = self.hub.subscribe(sensor, recorder)
            self._active[sensor] = (rid, recorder, handle)
        log.info("recording %s started", rid)
        return self._describe_active(rid, recorder)

    def _free_or_zero(self) -> int:
        try:
            return self.free_bytes(self.dir)
        except OSError:
            return 0

    def _failed_while_writing(self, recorder: Recorder) -> None:
        """``Recorder.on_failure`` (writer thread): the take ends here; the sensor may record again."""
        rid = recorder.path.stem
        with self._lock:
            entry = self._active.get(recorder.sensor)
            if entry is not None and entry[1] is recorder:
                del self._active[recorder.sensor]
            else:
                entry = None  # failed while stop() finished the file: stop() has unsubscribed it
            self._failed[rid] = recorder
        if entry is not None:
            self.hub.unsubscribe(entry[2])
        if self.metrics is not None:
            self.metrics.inc("movin_recording_failures_total", labels(sensor=recorder.sensor))

    def is_recording(self, sensor: str) -> bool:
        with self._lock:
            return sensor in self._active

    def stop(self, sensor: str) -> dict[str, Any]:
        with self._lock:
            entry = self._active.pop(sensor, None)
            failed = [(rid, r) for rid, r in self._failed.items() if r.sensor == sensor]
        if entry is None:
            if failed:
                rid, r = max(failed, key=lambda item: item[1].started)
                raise Conflict(f"sensor {sensor!r} is not recording: recording {rid} failed while writing "
                               f"({describe_error(r.error) if r.error else 'unknown error'})")
            raise Conflict(f"sensor {sensor!r} is not recording")
        rid, recorder, handle = entry
        self.hub.unsubscribe(handle)
        recorder.stop()
        if recorder.error is not None:  # the last writes (or the file's summary) failed
            error = recorder.error
            if isinstance(error, OSError):
                raise storage_error(f"recording {rid} failed while writing", error,
                                    free=f"{human_bytes(self._free_or_zero())} free in {self.dir}")
            raise Failed(f"recording {rid} failed while writing: {describe_error(error)}")
        log.info("recording %s stopped: %d frames, %d poses", rid, recorder.stats.frames, recorder.stats.poses)
        return self.info(rid)

    def close(self) -> None:
        """Stop every running recording (server shutdown): their files are finished properly."""
        for sensor in list(self._active):
            try:
                self.stop(sensor)
            except (Conflict, Failed, InsufficientStorage):
                pass

    # --- listing -----------------------------------------------------------------------------------

    def _describe_active(self, rid: str, recorder: Recorder) -> dict[str, Any]:
        """A recording this server runs or ran: running, or failed while writing."""
        s = recorder.stats
        duration = 0.0 if s.first_timestamp is None else s.last_timestamp - s.first_timestamp
        failed = recorder.state == RecordingState.FAILED
        try:
            size = recorder.path.stat().st_size
        except OSError:
            size = 0
        info = {
            "id": rid, "sensor": recorder.sensor,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(recorder.started)),
            "state": recorder.state.value, "error": None,
            "active": recorder.state == RecordingState.RECORDING, "complete": False, "frames": s.frames,
            "poses": s.poses, "duration_s": round(duration, 3), "bytes": size,
            "dropped": s.dropped, "bvh": f"/api/recordings/{rid}.bvh", "mcap": f"/api/recordings/{rid}.mcap",
        }
        if failed:
            info["error"] = (f"writing failed: {describe_error(recorder.error) if recorder.error else 'unknown'}; "
                             + ("no frame had reached the disk, the file was removed" if recorder.removed else
                                "the file keeps what was written before"))
            info["failed_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(recorder.failed_at or 0))
            info["file"] = not recorder.removed
        return info

    def path(self, rid: str) -> Path:
        if not _ID_RE.match(rid):
            raise NotFound(f"no recording {rid!r}")
        path = self.dir / f"{rid}.mcap"
        if not path.is_file():
            raise NotFound(f"no recording {rid!r}")
        return path

    def _active_by_id(self, rid: str) -> Recorder | None:
        """The recorder of ``rid`` while it runs, or after it failed (None: a finished file)."""
        with self._lock:
            for r, recorder, _ in self._active.values():
                if r == rid:
                    return recorder
            return self._failed.get(rid)

    def _running(self, rid: str) -> bool:
        recorder = self._active_by_id(rid)
        return recorder is not None and recorder.state == RecordingState.RECORDING

    def info(self, rid: str) -> dict[str, Any]:
        recorder = self._active_by_id(rid)
        if recorder is not None:
            return self._describe_active(rid, recorder)
        path = self.path(rid)
        st = path.stat()
        key = (st.st_mtime, st.st_size)
        cached = self._info_cache.get(rid)
        if cached is not None and cached[0] == key:
            return cached[1]
        try:
            rec = read_recording(path, points=False)
        except RecordingError as e:
            return {"id": rid, "sensor": "", "started": "", "state": "incomplete", "error": str(e),
                    "active": False, "complete": False, "frames": 0,
                    "poses": 0, "duration_s": 0.0, "bytes": st.st_size,
                    "bvh": f"/api/recordings/{rid}.bvh", "mcap": f"/api/recordings/{rid}.mcap"}
        frames = _count_frames(path)
        times = [p.timestamp for p in rec.poses]
        info = {
            "id": rid, "sensor": rec.sensor, "started": rec.meta.get("started", ""),
            "state": "complete" if rec.complete else "incomplete", "error": None, "active": False,
            "complete": rec.complete, "frames": frames, "poses": len(rec.poses),
            "duration_s": round(max(times) - min(times), 3) if times else 0.0, "bytes": st.st_size,
            "bvh": f"/api/recordings/{rid}.bvh", "mcap": f"/api/recordings/{rid}.mcap",
        }
        self._info_cache[rid] = (key, info)
        return info

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            gone = [(rid, r) for rid, r in self._failed.items() if r.removed]  # failed, left no file
        out = [(r.started, self._describe_active(rid, r)) for rid, r in gone]
        if self.dir.is_dir():
            for p in self.dir.glob("*.mcap"):
                if _ID_RE.match(p.stem):
                    try:
                        out.append((p.stat().st_mtime, self.info(p.stem)))
                    except (NotFound, FileNotFoundError):  # deleted meanwhile
                        continue
        return [info for _, info in sorted(out, key=lambda item: item[0], reverse=True)]

    # --- export --------------------------------------------------------------------------------------

    def bvh(self, rid: str, rate: int = 20) -> Path:
        """The BVH export: the recorded 20 Hz poses, or (rate 60) the display-rate stream."""
        path = self.path(rid)
        out = path.with_suffix(".bvh" if rate == 20 else f".{rate}hz.bvh")
        active = self._running(rid)
        if not active and out.is_file() and out.stat().st_mtime >= path.stat().st_mtime:
            return out
        target = path.with_name(f".{rid}.partial{'' if rate == 20 else f'.{rate}hz'}.bvh") if active else out
        return export_bvh(path, target, fps=float(rate), upsample=rate != 20)

    def delete(self, rid: str) -> None:
        if self._running(rid):
            raise Conflict(f"recording {rid!r} is running; stop it first")
        with self._lock:
            failed = self._failed.pop(rid, None)
        if failed is not None and failed.removed:
            return  # it left no file
        path = self.path(rid)
        for p in (path, path.with_suffix(".bvh"), path.with_suffix(".60hz.bvh")):
            p.unlink(missing_ok=True)
        self._info_cache.pop(rid, None)

    def repair_all(self) -> None:
        """Finish the files a killed server left behind (run once, in the background)."""
        if not self.dir.is_dir():
            return
        for p in self.dir.glob("*.mcap"):
            if self._active_by_id(p.stem) is None and not is_complete(p):
                try:
                    kept = repair_recording(p)
                    log.warning("recording %s was cut short (server killed?); repaired, %d messages kept", p.name,
                                kept)
                except (OSError, RecordingError) as e:
                    log.error("recording %s is torn and could not be repaired: %s", p.name, e)


def _count_frames(path: Path) -> int:
    """Point clouds in a recording: from the summary when the file is complete, else by reading."""
    if is_complete(path):
        from mcap.reader import make_reader

        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is not None and summary.statistics is not None:
                counts = summary.statistics.channel_message_counts
                return sum(counts.get(c.id, 0) for c in summary.channels.values() if c.topic.endswith("/points"))
        except Exception:  # noqa: BLE001 - fall back to reading the records
            pass
    return len(read_recording(path).frames)


EXPORT_RATES = (20, 60)  # the recorded poses, or the display-rate stream (tracker.upsample)


def router(recordings: Recordings) -> APIRouter:
    r = APIRouter(prefix="/api", tags=["recordings"])

    @r.post("/sensors/{sensor}/recordings", status_code=201, response_model=RecordingInfo,
            dependencies=[Depends(require_token)],
            responses={404: {"description": "Sensor not connected"}, 409: {"description": "Already recording"}})
    def start_recording(sensor: str = SensorName) -> dict[str, Any]:
        return recordings.start(sensor)

    @r.post("/sensors/{sensor}/recordings/stop", response_model=RecordingInfo,
            dependencies=[Depends(require_token)], responses={409: {"description": "Not recording"}})
    async def stop_recording(sensor: str = SensorName) -> dict[str, Any]:
        return await run_in_threadpool(recordings.stop, sensor)

    @r.get("/recordings", response_model=list[RecordingInfo])
    async def list_recordings() -> list[dict[str, Any]]:
        return await run_in_threadpool(recordings.list)

    @r.get("/recordings/{rid}.bvh", response_class=FileResponse,
           responses={200: {"content": {"text/plain": {}}, "description": "BVH file"},
                      404: {"description": "No such recording"}, 422: {"description": "No poses recorded"}})
    async def recording_bvh(rid: str = RecordingId,
                            rate: int = Query(20, description="20: the recorded poses; 60: the display-rate "
                                                              "stream (docs/recordings.md)")) -> FileResponse:
        if rate not in EXPORT_RATES:
            raise HTTPException(422, f"query parameter 'rate': {rate} is not one of {list(EXPORT_RATES)}")
        path = await run_in_threadpool(recordings.bvh, rid, rate)
        return FileResponse(path, media_type="text/plain; charset=utf-8", filename=f"{rid}.bvh")

    @r.get("/recordings/{rid}.mcap", response_class=FileResponse,
           responses={200: {"content": {"application/octet-stream": {}}, "description": "MCAP file"},
                      404: {"description": "No such recording"}})
    def recording_mcap(rid: str = RecordingId) -> FileResponse:
        return FileResponse(recordings.path(rid), media_type="application/octet-stream", filename=f"{rid}.mcap")

    @r.get("/recordings/{rid}", response_model=RecordingInfo, responses={404: {"description": "No such recording"}})
    async def recording_info(rid: str = RecordingId) -> dict[str, Any]:
        return await run_in_threadpool(recordings.info, rid)

    @r.delete("/recordings/{rid}", status_code=204, dependencies=[Depends(require_token)],
              responses={404: {"description": "No such recording"}, 409: {"description": "Still recording"}})
    def delete_recording(rid: str = RecordingId) -> None:
        recordings.delete(rid)

    return r


def install(app: FastAPI, hub: Any, settings: Any) -> Recordings:
    """App hook (server.app): the routes, plus a background repair of torn files at start-up."""
    server = getattr(app.state, "movin", None)
    recordings = Recordings(Path(settings.recordings_dir), hub, server,
                            min_free_bytes=getattr(settings, "min_free_bytes", 64 * 1024 * 1024),
                            metrics=getattr(server, "metrics", None))
    if server is not None:  # one measure of the disk for the whole server (tests replace it there)
        recordings.free_bytes = lambda path: server.free_bytes(path)
    if server is not None:
        server.busy.append(recordings.is_recording)  # a recording sensor's session is not evicted
    app.state.recordings = recordings
    app.include_router(router(recordings))
    threading.Thread(target=recordings.repair_all, name="recordings-repair", daemon=True).start()
    return recordings
