"""REST for recordings: start, stop, list, download (BVH export, raw MCAP), delete.

- ``POST /api/sensors/{sensor}/recordings`` starts recording a connected sensor (201; 409 if it is
  already recording, 404 if it is not connected);
- ``POST /api/sensors/{sensor}/recordings/stop`` stops it and finishes the file (200; 409 if idle);
- ``GET /api/recordings`` lists every recording, newest first, the running ones included;
- ``GET /api/recordings/{id}.bvh`` exports the motion as BVH (20 Hz, centimetres, the Bandai joint
  names); a running recording exports what has been flushed so far;
- ``GET /api/recordings/{id}.mcap`` the raw file (opens in Foxglove);
- ``DELETE /api/recordings/{id}``.

Writes (start, stop, delete) need the server token when one is set. ``Recordings`` raises the
domain errors of ``server.errors`` (and ``RecordingError`` for a file it cannot export); the app
maps them to HTTP statuses. Files live in
``Settings.recordings_dir`` as ``{id}.mcap`` (see ``server.recorder`` for the layout); a BVH
export is cached beside it as ``{id}.bvh``. Files a killed server left torn are repaired in the
background at start-up, and are listed and exported meanwhile all the same.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict
from starlette.concurrency import run_in_threadpool

from server.auth import require_token
from server.errors import Conflict, Failed, NotFound
from server.recorder import (
    Recorder,
    RecordingError,
    export_bvh,
    is_complete,
    read_recording,
    repair_recording,
)
from server.settings import SENSOR_NAME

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
    active: bool
    complete: bool
    frames: int
    poses: int
    duration_s: float
    bytes: int
    bvh: str
    mcap: str


class Recordings:
    """The recordings directory and the recorders running now (at most one per sensor)."""

    def __init__(self, directory: Path, hub: Any, server: Any = None) -> None:
        self.dir = Path(directory)
        self.hub = hub
        self.server = server  # server.app.Server: sessions and their calibrations (None in tests)
        self._lock = threading.Lock()
        self._active: dict[str, tuple[str, Recorder, Any]] = {}  # sensor -> (id, recorder, subscription)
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
            self.dir.mkdir(parents=True, exist_ok=True)
            rid = self._new_id(sensor)
            recorder = Recorder(self.dir / f"{rid}.mcap", sensor, skeleton=skeleton,
                                calibration=None if session is None else session.calibration)
            handle = self.hub.subscribe(sensor, recorder)
            self._active[sensor] = (rid, recorder, handle)
        log.info("recording %s started", rid)
        return self._describe_active(rid, recorder)

    def stop(self, sensor: str) -> dict[str, Any]:
        with self._lock:
            entry = self._active.pop(sensor, None)
        if entry is None:
            raise Conflict(f"sensor {sensor!r} is not recording")
        rid, recorder, handle = entry
        self.hub.unsubscribe(handle)
        recorder.stop()
        if recorder.error is not None:
            raise Failed(f"recording {rid} failed while writing: {recorder.error}")
        log.info("recording %s stopped: %d frames, %d poses", rid, recorder.stats.frames, recorder.stats.poses)
        return self.info(rid)

    def close(self) -> None:
        """Stop every running recording (server shutdown): their files are finished properly."""
        for sensor in list(self._active):
            try:
                self.stop(sensor)
            except (Conflict, Failed):
                pass

    # --- listing -----------------------------------------------------------------------------------

    def _describe_active(self, rid: str, recorder: Recorder) -> dict[str, Any]:
        s = recorder.stats
        duration = 0.0 if s.first_timestamp is None else s.last_timestamp - s.first_timestamp
        return {
            "id": rid, "sensor": recorder.sensor,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(recorder.started)),
            "active": True, "complete": False, "frames": s.frames, "poses": s.poses,
            "duration_s": round(duration, 3), "bytes": recorder.path.stat().st_size if recorder.path.exists() else 0,
            "dropped": s.dropped, "bvh": f"/api/recordings/{rid}.bvh", "mcap": f"/api/recordings/{rid}.mcap",
        }

    def path(self, rid: str) -> Path:
        if not _ID_RE.match(rid):
            raise NotFound(f"no recording {rid!r}")
        path = self.dir / f"{rid}.mcap"
        if not path.is_file():
            raise NotFound(f"no recording {rid!r}")
        return path

    def _active_by_id(self, rid: str) -> Recorder | None:
        with self._lock:
            for r, recorder, _ in self._active.values():
                if r == rid:
                    return recorder
        return None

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
            return {"id": rid, "sensor": "", "started": "", "active": False, "complete": False, "frames": 0,
                    "poses": 0, "duration_s": 0.0, "bytes": st.st_size, "error": str(e),
                    "bvh": f"/api/recordings/{rid}.bvh", "mcap": f"/api/recordings/{rid}.mcap"}
        frames = _count_frames(path)
        times = [p.timestamp for p in rec.poses]
        info = {
            "id": rid, "sensor": rec.sensor, "started": rec.meta.get("started", ""), "active": False,
            "complete": rec.complete, "frames": frames, "poses": len(rec.poses),
            "duration_s": round(max(times) - min(times), 3) if times else 0.0, "bytes": st.st_size,
            "bvh": f"/api/recordings/{rid}.bvh", "mcap": f"/api/recordings/{rid}.mcap",
        }
        self._info_cache[rid] = (key, info)
        return info

    def list(self) -> list[dict[str, Any]]:
        if not self.dir.is_dir():
            return []
        paths = sorted(self.dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True)
        out = []
        for p in paths:
            if _ID_RE.match(p.stem):
                try:
                    out.append(self.info(p.stem))
                except NotFound:  # deleted meanwhile
                    continue
        return out

    # --- export --------------------------------------------------------------------------------------

    def bvh(self, rid: str, rate: int = 20) -> Path:
        """The BVH export: the recorded 20 Hz poses, or (rate 60) the display-rate stream."""
        path = self.path(rid)
        out = path.with_suffix(".bvh" if rate == 20 else f".{rate}hz.bvh")
        active = self._active_by_id(rid) is not None
        if not active and out.is_file() and out.stat().st_mtime >= path.stat().st_mtime:
            return out
        target = path.with_name(f".{rid}.partial{'' if rate == 20 else f'.{rate}hz'}.bvh") if active else out
        return export_bvh(path, target, fps=float(rate), upsample=rate != 20)

    def delete(self, rid: str) -> None:
        if self._active_by_id(rid) is not None:
            raise Conflict(f"recording {rid!r} is running; stop it first")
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
    recordings = Recordings(Path(settings.recordings_dir), hub, server)
    app.state.recordings = recordings
    app.include_router(router(recordings))
    threading.Thread(target=recordings.repair_all, name="recordings-repair", daemon=True).start()
    return recordings
