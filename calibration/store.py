"""The persisted calibration of one sensor: a versioned JSON document plus its background arrays.

Layout of ``calibration.json`` (``FORMAT_VERSION`` 1)::

    {
      "format": "movin-calibration", "format_version": 1,
      "sensor_id": "lidar0", "created": "2024-05-01T12:00:00+00:00",
      "sensor": {SensorSpec fields},
      "T_world_sensor": [[4 x 4]],
      "ground": {"plane": [a, b, c, d], "height": m, "pitch": rad, "roll": rad, "n_inliers": n, "rms": m}
                | null,
      "background": {"kind": "beam" | "voxel", "file": "calibration.background.npz", "sha256": "..."}
                  | {"kind": ..., "arrays": {name: {"dtype": ..., "shape": [...], "data": [...]}}}
                  | null,
      "parameters": {"ground": {...}, "segment": {...}}
    }

The background arrays live in a sibling ``.npz`` (10752 beams do not belong in hand-readable JSON);
the JSON names it and carries its sha256, so a stale or swapped file is caught on load. ``to_dict``
can also inline them (the REST API sends one document; a non-finite entry, the infinite range of a
beam that never returned, is written as the string ``"inf"``: JSON has no Infinity). Both files
are written to a temporary file in the same folder and moved into place with ``os.replace``, the
npz first, so a reader never sees a JSON that points at a missing or half-written npz. Everything
is validated on load (every number finite and in its range); each failure raises
``CalibrationError`` naming the offending key and value.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from calibration.background import BeamBackground, VoxelBackground
from calibration.errors import CalibrationError
from calibration.ground import GroundEstimate
from calibration.spherical import SphericalBackground
from model.sensor import SensorSpec

FORMAT = "movin-calibration"
FORMAT_VERSION = 1
_REQUIRED = ("format", "format_version", "sensor_id", "created", "sensor", "T_world_sensor", "ground",
             "background", "parameters")


def default_transform(height: float = 0.0) -> np.ndarray:
    """T_world_sensor (4, 4) of a level sensor: sensor x (forward) -> world z, y (left) -> x, z -> y."""
    T = np.eye(4)
    T[:3, :3] = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
    T[1, 3] = height
    return T


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields, not objects
class Calibration:
    """Everything the per-frame pipeline needs to turn a sensor frame into the person in the world."""

    sensor_id: str = "lidar0"
    T_world_sensor: np.ndarray = field(default_factory=default_transform)
    ground: GroundEstimate | None = None
    background: BeamBackground | VoxelBackground | SphericalBackground | None = None
    sensor: SensorSpec = field(default_factory=SensorSpec)
    parameters: dict = field(default_factory=dict)
    created: str = field(default_factory=_now)

    @property
    def has_ground(self) -> bool:
        return self.ground is not None

    def with_ground(self, ground: GroundEstimate, **parameters) -> Calibration:
        params = dict(self.parameters)
        if parameters:
            params["ground"] = parameters
        return dataclasses.replace(
            self, T_world_sensor=ground.T_world_sensor.copy(), ground=ground, parameters=params,
            created=_now(),
        )

    def with_background(self, background: BeamBackground | VoxelBackground | SphericalBackground | None) -> Calibration:
        return dataclasses.replace(self, background=background, created=_now())

    def with_parameters(self, **sections: dict) -> Calibration:
        return dataclasses.replace(self, parameters={**self.parameters, **sections}, created=_now())

    # ---- documents -------------------------------------------------------------------------

    def to_dict(self, *, inline_background: bool = True) -> dict:
        """The JSON document. With ``inline_background=False`` the background entry is left for
        ``save`` to fill with the sibling file's name and hash."""
        ground = None
        if self.ground is not None:
            g = self.ground
            ground = {
                "plane": [float(v) for v in g.plane], "height": g.height, "pitch": g.pitch,
                "roll": g.roll, "n_inliers": g.n_inliers, "rms": g.rms,
            }
        background = None
        if self.background is not None:
            arrays = self.background.to_arrays()
            background = {"kind": str(arrays["kind"])}
            if inline_background:
                background["arrays"] = {
                    k: {"dtype": str(v.dtype), "shape": list(v.shape), "data": _inline_data(v)}
                    for k, v in arrays.items() if k != "kind"
                }
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "sensor_id": self.sensor_id,
            "created": self.created,
            "sensor": dataclasses.asdict(self.sensor),
            "T_world_sensor": np.asarray(self.T_world_sensor, dtype=float).tolist(),
            "ground": ground,
            "background": background,
            "parameters": self.parameters,
        }

    @classmethod
    def from_dict(cls, doc: dict, *, base_dir: str | Path | None = None) -> Calibration:
        """Validate and rebuild. ``base_dir`` resolves a background ``file`` reference."""
        if not isinstance(doc, dict):
            raise CalibrationError(f"calibration document is a {type(doc).__name__}, expected an object")
        missing = [k for k in _REQUIRED if k not in doc]
        if missing:
            raise CalibrationError(f"calibration document is missing keys {missing}")
        _check_numbers(doc)
        if doc["format"] != FORMAT:
            raise CalibrationError(f"calibration 'format' is {doc['format']!r}, expected {FORMAT!r}")
        if doc["format_version"] != FORMAT_VERSION:
            raise CalibrationError(
                f"calibration format_version {doc['format_version']!r} is not supported "
                f"(this build reads version {FORMAT_VERSION})"
            )
        if not isinstance(doc["sensor_id"], str) or not doc["sensor_id"]:
            raise CalibrationError(f"calibration 'sensor_id' {doc['sensor_id']!r} is not a non-empty string")
        sensor = _sensor_from(doc["sensor"])
        T = _transform_from(doc["T_world_sensor"])
        ground = _ground_from(doc["ground"], T)
        background = _background_from(doc["background"], sensor, base_dir)
        parameters = doc["parameters"]
        if not isinstance(parameters, dict) or not all(isinstance(v, dict) for v in parameters.values()):
            raise CalibrationError(f"calibration 'parameters' {parameters!r} is not an object of objects")
        if "segment" in parameters:
            from calibration.segment import SegmentConfig

            SegmentConfig.from_dict(parameters["segment"])
        return cls(
            sensor_id=doc["sensor_id"], T_world_sensor=T, ground=ground, background=background,
            sensor=sensor, parameters=parameters, created=str(doc["created"]),
        )

    # ---- files -----------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (JSON) and, with a background, ``<stem>.background.npz`` beside it.

        Both files are written in full before either replaces the old one, so a write that fails
        (a full disk) leaves the previous calibration as it was, never a new background beside the
        old document; the ``OSError`` is raised."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = self.to_dict(inline_background=False)
        files: list[tuple[Path, bytes]] = []
        if self.background is not None:
            npz_path = path.with_name(path.stem + ".background.npz")
            buffer = io.BytesIO()
            np.savez(buffer, **self.background.to_arrays())
            payload = buffer.getvalue()
            files.append((npz_path, payload))
            doc["background"]["file"] = npz_path.name
            doc["background"]["sha256"] = hashlib.sha256(payload).hexdigest()
        files.append((path, (json.dumps(doc, indent=2) + "\n").encode()))
        atomic_write_all(files)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise CalibrationError(f"cannot read calibration file {str(path)!r}: {e.strerror}") from e
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise CalibrationError(f"calibration file {str(path)!r} is not valid JSON: {e}") from e
        return cls.from_dict(doc, base_dir=path.parent)


def _inline_data(values: np.ndarray) -> list:
    """An array's entries for the JSON document; JSON has no Infinity, so a non-finite float (the
    infinite range of a beam that never returned) is written as the string ``"inf"`` (``"-inf"``,
    ``"nan"``), which ``np.asarray(..., dtype)`` reads back."""
    data = values.ravel().tolist()
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        data = [v if math.isfinite(v) else str(v) for v in data]
    return data


def atomic_write(path: Path, payload: bytes) -> None:
    atomic_write_all([(path, payload)])


def atomic_write_all(files: list[tuple[Path, bytes]]) -> None:
    """Write every (path, payload) to a temporary file beside it, then rename them all into place
    (renaming needs no free space); if any write fails, no file is replaced and the error is raised."""
    temps: list[str] = []
    try:
        for path, payload in files:
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            temps.append(tmp)
            with os.fdopen(fd, "wb") as f:
                f.write(payload)
                f.flush()
                os.fsync(f.fileno())
        for (path, _), tmp in zip(files, temps, strict=True):
            os.replace(tmp, path)
    except BaseException:
        for tmp in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise


# Accepted ranges of the numbers of a document (a value outside gets a CalibrationError naming it).
# A document that loads must also run: a sensor 1e308 m away or a NaN margin would silently stop
# every frame from finding the person.
MAX_TRANSLATION_M = 1000.0
MAX_BEAMS = 1 << 22  # rows x cols of a sensor grid (a Mid-360 frame is 1 x 20,000, a D455 480 x 848)
_SENSOR_BOUNDS = {"h_fov_deg": (1e-3, 360.0), "v_fov_deg": (1e-3, 180.0), "rows": (1, 4096), "cols": (1, 65536),
                  "rate_hz": (0.1, 1000.0), "max_range": (0.01, 1000.0), "min_range": (0.0, 1000.0)}
_GROUND_BOUNDS = {"height": (-100.0, 100.0), "pitch": (-np.pi, np.pi), "roll": (-np.pi, np.pi),
                  "rms": (0.0, 100.0), "n_inliers": (0, 2**63 - 1)}
_BACKGROUND_PARAMS = {"beam": ("margin", "slope", "spread_k", "quantile"), "voxel": ("voxel_size", "margin", "slope"),
                      "spherical": ("az_bin_deg", "el_bin_deg", "margin", "slope", "spread_k", "quantile",
                                    "neighbourhood", "min_range", "room_radius", "room_slope", "room_voxel")}
_BACKGROUND_BOUNDS = {"margin": (0.0, 10.0), "slope": (0.0, 1.0), "spread_k": (0.0, 100.0), "quantile": (0.0, 1.0),
                      "voxel_size": (1e-4, 10.0), "az_bin_deg": (0.01, 10.0), "el_bin_deg": (0.01, 10.0),
                      "neighbourhood": (0.0, 5.0), "min_range": (0.0, 100.0), "room_radius": (0.0, 1.0),
                      "room_slope": (0.0, 1.0), "room_voxel": (1e-3, 0.5)}
_BEAM_ARRAY_BOUNDS = {"range": (0.0, 1e4), "spread": (0.0, 1e4), "hit_fraction": (0.0, 1.0)}
# per bin as per beam (+inf range: a bin the empty room never sampled); the room's points within 10 km
_ARRAY_BOUNDS = {"beam": _BEAM_ARRAY_BOUNDS,
                 "spherical": {"range": (0.0, 1e4), "spread": (0.0, 1e4), "room_points": (-1e4, 1e4)}}


def _check_numbers(doc) -> None:
    """Every number in the document finite and of float range, wherever it is: NaN, Infinity and
    integers past float range (which ``json.loads`` accepts) are refused, naming where they are.
    The inline background arrays are checked as arrays (``_check_background_arrays``): a beam that
    never returned has an infinite background range."""
    stack = [(doc, "")]
    while stack:
        value, where = stack.pop()
        if where == "background.arrays":
            continue
        if isinstance(value, dict):
            stack.extend((v, f"{where}.{k}" if where else str(k)) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, f"{where}[{i}]") for i, v in enumerate(value))
        elif isinstance(value, float) and not np.isfinite(value):
            raise CalibrationError(f"calibration {where!r} is non-finite ({value}): numbers must be finite")
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > 2**63:
            raise CalibrationError(f"calibration {where!r} is an integer out of range")


def _in_range(value, bounds: tuple[float, float], key: str, *, integer: bool = False):
    lo, hi = bounds
    ok_type = not isinstance(value, bool) and isinstance(value, (int, np.integer) if integer else
                                                        (int, float, np.integer, np.floating))
    if not ok_type or not np.isfinite(value):
        kind = "an integer" if integer else "a finite number"
        raise CalibrationError(f"calibration {key!r} must be {kind}, got {str(value)[:40]}")
    if not lo <= value <= hi:
        raise CalibrationError(f"calibration {key!r} must be in [{lo:g}, {hi:g}], got {value!r}")
    return value


def _sensor_from(value) -> SensorSpec:
    if not isinstance(value, dict):
        raise CalibrationError(f"calibration 'sensor' {value!r} is not an object")
    try:
        spec = SensorSpec.from_json(json.dumps(value))
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"calibration 'sensor' is invalid: {e}") from e
    for name, bounds in _SENSOR_BOUNDS.items():
        _in_range(getattr(spec, name), bounds, f"sensor.{name}", integer=name in ("rows", "cols"))
    if spec.rows * spec.cols > MAX_BEAMS:  # a per-beam grid is allocated from these: bound its size
        raise CalibrationError(f"calibration 'sensor.rows' x 'sensor.cols' must be at most {MAX_BEAMS}, "
                               f"got {spec.rows} x {spec.cols}")
    if not spec.min_range < spec.max_range:
        raise CalibrationError(f"calibration 'sensor.min_range' {spec.min_range!r} is not below "
                               f"'sensor.max_range' {spec.max_range!r}")
    return spec


def _matrix(value, shape: tuple[int, ...], key: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"calibration {key!r} is not numeric: {value!r}") from e
    if array.shape != shape:
        raise CalibrationError(f"calibration {key!r} has shape {array.shape}, expected {shape}")
    if not np.isfinite(array).all():
        raise CalibrationError(f"calibration {key!r} has non-finite entries")
    return array


def _transform_from(value) -> np.ndarray:
    T = _matrix(value, (4, 4), "T_world_sensor")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise CalibrationError(f"calibration 'T_world_sensor' last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    for i in range(3):
        _in_range(float(T[i, 3]), (-MAX_TRANSLATION_M, MAX_TRANSLATION_M), f"T_world_sensor[{i}][3]")
    R = T[:3, :3]
    error = np.abs(R @ R.T - np.eye(3)).max()
    if error > 1e-6 or np.linalg.det(R) < 0:
        raise CalibrationError(
            f"calibration 'T_world_sensor' rotation is not a proper rotation "
            f"(|R R^T - I| = {error:.2e}, det = {np.linalg.det(R):.4f})"
        )
    return T


def _ground_from(value, T: np.ndarray) -> GroundEstimate | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise CalibrationError(f"calibration 'ground' {value!r} is not an object or null")
    missing = [k for k in ("plane", "height", "pitch", "roll", "n_inliers", "rms") if k not in value]
    if missing:
        raise CalibrationError(f"calibration 'ground' is missing keys {missing}")
    plane = _matrix(value["plane"], (4,), "ground.plane")
    if abs(np.linalg.norm(plane[:3]) - 1.0) > 1e-6:
        raise CalibrationError(f"calibration 'ground.plane' normal {plane[:3].tolist()} is not unit length")
    scalars = {k: float(_in_range(value[k], _GROUND_BOUNDS[k], f"ground.{k}"))
               for k in ("height", "pitch", "roll", "rms")}
    n_inliers = int(_in_range(value["n_inliers"], _GROUND_BOUNDS["n_inliers"], "ground.n_inliers", integer=True))
    return GroundEstimate(plane=plane, T_world_sensor=T, n_inliers=n_inliers, **scalars)


def _decode_inline(arrays) -> dict[str, np.ndarray]:
    if not isinstance(arrays, dict):
        raise CalibrationError("calibration 'background.arrays' is not an object")
    out = {}
    for name, entry in arrays.items():
        try:
            out[name] = np.asarray(entry["data"], dtype=entry["dtype"]).reshape(entry["shape"])
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"calibration background array {name!r} is malformed: {e}") from e
    return out


def _background_from(value, sensor: SensorSpec, base_dir):
    if value is None:
        return None
    if not isinstance(value, dict) or "kind" not in value:
        raise CalibrationError(f"calibration 'background' {str(value)[:80]!r} has no 'kind'")
    if "arrays" in value:
        arrays = _decode_inline(value["arrays"])
    elif "file" in value:
        if base_dir is None:
            raise CalibrationError("calibration background refers to a file but no folder was given")
        npz_path = Path(base_dir) / value["file"]
        try:
            payload = npz_path.read_bytes()
        except OSError as e:
            raise CalibrationError(f"cannot read background file {str(npz_path)!r}: {e.strerror}") from e
        digest = hashlib.sha256(payload).hexdigest()
        if "sha256" in value and digest != value["sha256"]:
            raise CalibrationError(
                f"background file {str(npz_path)!r} has sha256 {digest[:12]}…, the calibration "
                f"expects {str(value['sha256'])[:12]}… (stale or replaced file)"
            )
        try:
            with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (OSError, ValueError) as e:
            raise CalibrationError(f"background file {str(npz_path)!r} is not a valid npz: {e}") from e
    else:
        raise CalibrationError("calibration 'background' has neither 'file' nor 'arrays'")
    arrays.setdefault("kind", np.array(value["kind"]))
    if str(arrays["kind"]) != value["kind"]:
        raise CalibrationError(
            f"background arrays are of kind {str(arrays['kind'])!r}, the calibration says {value['kind']!r}"
        )
    if value["kind"] == "spherical" and np.shape(arrays.get("params")) == (len(_BACKGROUND_PARAMS["spherical"]),):
        _check_background_arrays(arrays)  # a NaN parameter cannot even build this model: name it first
    background = background_from_arrays(arrays, sensor)  # shapes and keys first, then the ranges
    _check_background_arrays(arrays)
    return background


def _check_background_arrays(arrays: dict) -> None:
    """The background's parameters and per-beam arrays in range (an npz can hold NaN as well as JSON)."""
    kind = str(np.asarray(arrays["kind"]))
    names = _BACKGROUND_PARAMS.get(kind)
    if names is None or "params" not in arrays:
        return  # background_from_arrays names what is wrong
    try:
        params = np.asarray(arrays["params"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"calibration background params are not numeric: {e}") from e
    for name, v in zip(names, params, strict=False):
        _in_range(float(v), _BACKGROUND_BOUNDS[name], f"background.params.{name}")
    for name, (lo, hi) in _ARRAY_BOUNDS.get(kind, {}).items():
        if name not in arrays:
            continue
        try:
            values = np.asarray(arrays[name], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"calibration background {name!r} is not numeric: {e}") from e
        bad = ~(np.isfinite(values) & (values >= lo) & (values <= hi))
        if name == "range":  # +inf: the beam never returned in the empty room, no background there
            bad &= ~np.isposinf(values)
        if bad.any():
            i = int(np.flatnonzero(bad.reshape(-1))[0])
            raise CalibrationError(f"calibration background {name!r}[{i}] is {values.reshape(-1)[i]}: "
                                   f"must be finite and in [{lo:g}, {hi:g}]")


def background_from_arrays(arrays: dict, spec: SensorSpec | None = None):
    """Rebuild a ``BeamBackground``, ``VoxelBackground`` or ``SphericalBackground`` from ``to_arrays``."""
    if "kind" not in arrays:
        raise CalibrationError("background arrays have no 'kind'")
    kind = str(np.asarray(arrays["kind"]))
    if kind == "beam":
        return BeamBackground.from_arrays(arrays, spec)
    if kind == "voxel":
        return VoxelBackground.from_arrays(arrays)
    if kind == "spherical":
        return SphericalBackground.from_arrays(arrays)
    raise CalibrationError(f"unknown background kind {kind!r}, expected 'beam', 'voxel' or 'spherical'")
