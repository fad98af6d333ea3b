"""Server settings: dataclass defaults, then a ``--config`` file, then ``MOVIN_*`` variables, then flags.

Every field can be set in the config file (TOML or JSON, the field names as keys) and from the
environment as ``MOVIN_<FIELD>`` (``MOVIN_TOKEN``, ``MOVIN_DATA_DIR``, ``MOVIN_PORT``, ...). Unknown
config keys and values that do not parse fail at start-up, naming the key and the value.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import tomllib

from formats.protocol import SENSOR_NAME, valid_sensor_name
from formats.sources import NONE, is_source
from tracker.live import LOST_AFTER


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "movin"


@dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    source: str = "none"  # "none" | "sim:CLIP.bvh" | "replay:SESSION.npz" | a sensors SOURCE ("ros:BAG", ...)
    source_sensor: str = "sim"  # the sensor name a --source feeds
    checkpoint: str | None = None  # None: the shipped weights
    data_dir: Path = dataclasses.field(default_factory=default_data_dir)
    token: str | None = None  # MOVIN_TOKEN: required by ingest, calibration writes, recordings
    vmc: str | None = None  # "HOST:PORT[,HOST:PORT2,...]" for the VMC/OSC output, one a person (server.vmc)
    vmc_rate: int = 20  # 20: one VMC frame per sensor frame; 60: the display-rate stream (server.display)
    # Ingest limits.
    max_message_bytes: int = 4 * 1024 * 1024  # one WebSocket message; larger closes with 1009
    max_points: int = 100_000  # per frame (= formats.protocol.DEFAULT_MAX_POINTS, docs/protocol.md)
    max_ingest_hz: float = 60.0  # per connection, 3x the sensor's rate
    ingest_burst: int = 20
    max_json_bytes: int = 1024 * 1024  # one JSON ingest frame; larger ones are answered unparsed (send MOVL)
    json_bytes_per_s: int = 2 * 1024 * 1024  # JSON parsed per ingest connection; beyond, frames drop unparsed
    # HTTP and connection limits (server.limits).
    max_body_bytes: int = 64 * 1024  # a REST request body; larger gets 413 unread
    max_calibration_bytes: int = 16 * 1024 * 1024  # the body of PUT .../calibration (inline background)
    max_connections: int = 1024  # open TCP connections (HTTP and WebSocket); a new one beyond gets 503
    request_timeout_s: float = 30.0  # a request's headers and body must arrive within this
    client_timeout_s: float = 20.0  # WebSocket ping interval and timeout, and the deadline of one send
    allowed_origins: str | None = None  # browser origins besides the server's own, comma-separated ("*": any)
    # Ingest sanity (server.ingest): what a sensor may send.
    max_timestamp_s: float = 2.0 ** 32  # timestamps must be in [0, this] s (Unix time or a device clock)
    max_coordinate_m: float = 1000.0  # points with a coordinate beyond +-this are dropped (counted)
    session_idle_s: float = 300.0  # a session without a driver and without frames this long is closed
    # Data disk.
    min_free_bytes: int = 64 * 1024 * 1024  # a recording does not start with less free (507)
    low_space_bytes: int = 1024 * 1024 * 1024  # /api/health warns below this
    # Queues.
    session_queue: int = 3  # frames waiting for the pipeline; the oldest is dropped beyond
    client_queue: int = 8  # poses waiting for one slow WebSocket client
    recent_frames: int = 50  # raw frames kept for ground estimation
    max_sensors: int = 16  # sessions (each holds a model instance)
    capture_timeout_s: float = 10.0  # a calibration capture fails after this long without frames
    lost_after: int = LOST_AFTER  # frames without a person before the tracker loses them (tracker.live)
    max_people: int = 4  # people tracked per sensor; more person-sized clusters are counted (tracker.people)
    torch_threads: int = 1  # the server shares its cores with the ingest and fan-out
    smoothing: bool = True  # One Euro pose filter between the model and the IK (model.smoothing)
    body_scale: bool = True  # size the network's body to the person's cloud (model.bodyscale)
    log_level: str = "info"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"Settings: {f.name} must be a finite number, got {value}")
        if not (0 <= self.port <= 65535):
            raise ValueError(f"Settings: port must be 0..65535, got {self.port}")
        if not valid_sensor_name(self.source_sensor):
            raise ValueError(f"Settings: source_sensor {self.source_sensor!r} does not match {SENSOR_NAME}")
        if self.source != NONE and not is_source(self.source):
            raise ValueError(f"Settings: source must be none, sim:CLIP.bvh, replay:FILE or a sensor SOURCE "
                             f"(docs/sensors.md), got {self.source!r}")
        for name in ("max_message_bytes", "max_points", "ingest_burst", "session_queue", "client_queue",
                     "recent_frames", "lost_after", "torch_threads", "max_sensors", "max_json_bytes",
                     "json_bytes_per_s", "max_body_bytes", "max_calibration_bytes", "max_connections",
                     "min_free_bytes", "low_space_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"Settings: {name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= self.max_people <= 64:
            raise ValueError(f"Settings: max_people must be in 1..64, got {self.max_people}")
        if not self.capture_timeout_s > 0:
            raise ValueError(f"Settings: capture_timeout_s must be > 0, got {self.capture_timeout_s}")
        for name in ("request_timeout_s", "client_timeout_s"):
            if not 0 < getattr(self, name) <= 3600:
                raise ValueError(f"Settings: {name} must be in (0, 3600] s, got {getattr(self, name)}")
        for name in ("max_timestamp_s", "max_coordinate_m", "session_idle_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"Settings: {name} must be > 0, got {getattr(self, name)}")
        if not self.max_ingest_hz > 0:
            raise ValueError(f"Settings: max_ingest_hz must be > 0, got {self.max_ingest_hz}")
        if self.token is not None and not self.token:
            raise ValueError("Settings: token is set but empty (unset MOVIN_TOKEN to disable auth)")
        if self.vmc is not None:
            for target in self.vmc.split(","):  # one destination a person, in order
                parse_host_port(target.strip(), default_port=39539)
        for origin in (self.allowed_origins or "").split(","):
            origin = origin.strip()
            if origin and origin != "*" and not re.fullmatch(r"(https?://[^/\s]+|null)/?", origin):
                raise ValueError(f"Settings: allowed_origins entry {origin!r} is not scheme://host[:port] "
                                 "(e.g. http://localhost:3000), null or *")
        if self.vmc_rate not in (20, 60):
            raise ValueError(f"Settings: vmc_rate must be 20 or 60, got {self.vmc_rate!r}")

    @property
    def calibration_dir(self) -> Path:
        return Path(self.data_dir) / "calibrations"

    @property
    def recordings_dir(self) -> Path:
        return Path(self.data_dir) / "recordings"

    def replace(self, **changes: Any) -> Settings:
        return dataclasses.replace(self, **changes)


def parse_host_port(text: str, *, default_port: int) -> tuple[str, int]:
    """``"HOST:PORT"``, ``"HOST"`` or ``":PORT"`` -> (host, port)."""
    host, _, port = text.rpartition(":") if ":" in text else (text, "", "")
    host = host or "127.0.0.1"
    try:
        port_n = int(port) if port else default_port
    except ValueError:
        raise ValueError(f"expected HOST:PORT, got {text!r} (port {port!r} is not a number)") from None
    if not (1 <= port_n <= 65535):
        raise ValueError(f"expected HOST:PORT, got {text!r} (port {port_n} out of 1..65535)")
    return host, port_n


def _coerce(name: str, raw: Any) -> Any:
    """Convert a config/env value to the field's type, naming the key on failure."""
    field = {f.name: f for f in fields(Settings)}[name]
    kind = str(field.type)
    try:
        if raw is None:
            return None
        if name == "data_dir":
            return Path(raw).expanduser()
        if kind.startswith("bool"):
            if isinstance(raw, bool):
                return raw
            text = str(raw).strip().lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if kind.startswith("int"):
            if isinstance(raw, bool):
                raise ValueError
            return int(raw)
        if kind.startswith("float"):
            return float(raw)
        return str(raw)
    except (TypeError, ValueError):
        raise ValueError(f"Settings: {name} = {raw!r} is not a valid {kind}") from None


def load_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a TOML or JSON settings file; unknown keys fail naming them."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"Settings: cannot read config file {str(path)!r}: {e.strerror}") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"Settings: config file {str(path)!r} does not parse: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"Settings: config file {str(path)!r} must hold a table of settings")
    known = {f.name for f in fields(Settings)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"Settings: unknown keys {unknown} in {str(path)!r} (known: {sorted(known)})")
    return {k: _coerce(k, v) for k, v in data.items()}


def load_env(environ: dict[str, str] | None = None) -> dict[str, Any]:
    environ = dict(os.environ if environ is None else environ)
    out: dict[str, Any] = {}
    for f in fields(Settings):
        key = f"MOVIN_{f.name.upper()}"
        if key in environ:
            out[f.name] = _coerce(f.name, environ[key])
    return out


def resolve(config: str | None = None, environ: dict[str, str] | None = None,
            **flags: Any) -> Settings:
    """Defaults < config file < environment < flags (flags that are None are not set)."""
    values: dict[str, Any] = {}
    env = load_env(environ)
    config = flags.pop("config", None) or config or (os.environ if environ is None else environ).get(
        "MOVIN_CONFIG")
    if config:
        values.update(load_config_file(config))
    values.update(env)
    values.update({k: v for k, v in flags.items() if v is not None})
    if "data_dir" in values:
        values["data_dir"] = Path(values["data_dir"]).expanduser()
    return Settings(**values)
