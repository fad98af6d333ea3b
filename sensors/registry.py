"""SOURCE strings: ``scheme:argument`` -> an opened ``Source``.

One table (``SCHEMES``) names every scheme, the module that opens it, the pip extra its vendor
library comes with and the syntax a user types. Modules are imported only when their scheme is
opened, so a missing vendor library (or a missing module) fails that scheme alone, at once, with a
message naming the extra to install; every other scheme keeps working. Each module exposes
``open(arg: str, name: str) -> Source``, ``arg`` being the text after the scheme's colon and
``name`` the whole SOURCE string.

``open_source`` hands back the source with its timestamps repaired (``sensors.clock``): frames
leave this package on one monotonic clock whatever the device or file did.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from sensors.base import MissingExtra, Source, SourceError, SourceStats

MAX_NOTES = 5  # malformed reasons kept in SourceStats.notes


@dataclass(frozen=True)
class Scheme:
    name: str  # the text before the colon
    module: str  # the module whose ``open(arg, name)`` opens it
    extra: str | None  # the pip extra that installs its vendor library (None: core dependencies only)
    syntax: str  # as a user types it
    summary: str


SCHEMES: dict[str, Scheme] = {s.name: s for s in (
    Scheme("sim", "sensors.virtual", None, "sim:CLIP.bvh",
           "the virtual LiDAR playing a BVH clip in a loop, after one second of empty room"),
    Scheme("replay", "sensors.replay", None, "replay:SESSION.npz|RECORDING.mcap",
           "a `movin simulate` session file (or, above this package, a recording) at its recorded timing"),
    Scheme("ros", "sensors.ros", "ros", "ros:BAG[#TOPIC]",
           "sensor_msgs/PointCloud2 from a ROS 1 .bag or a ROS 2 bag (.db3 / .mcap)"),
    Scheme("pcd", "sensors.pcd", None, "pcd:FOLDER",
           "one .pcd / .ply file a frame, timestamps from a sidecar file or the frame rate"),
    Scheme("realsense", "sensors.realsense", "realsense", "realsense:[SERIAL|FILE.bag]",
           "an Intel RealSense depth camera (live) or its .bag recording"),
    Scheme("ouster", "sensors.ouster", "ouster", "ouster:HOST | ouster:FILE.pcap|.osf",
           "an Ouster OS0/OS1/OS2 (live) or its recording"),
    Scheme("velodyne", "sensors.velodyne", None, "velodyne:FILE.pcap | velodyne:udp[:PORT]",
           "a Velodyne spinning LiDAR: a pcap capture or live UDP packets"),
    Scheme("livox", "sensors.livox", None, "livox:udp[:IP] | livox:FILE.lvx2",
           "a Livox Mid-360 / HAP over the SDK 2 protocol (live) or an .lvx2 recording"),
)}

# Top-level names of the vendor libraries, so an ImportError of one of them is reported as the
# extra to install rather than as a bug.
VENDOR_LIBRARIES: dict[str, str] = {"rosbags": "ros", "pyrealsense2": "realsense", "ouster": "ouster"}


def parse_source(spec: str) -> tuple[Scheme, str]:
    """``"ros:run.bag#/points"`` -> (the ros scheme, ``"run.bag#/points"``); unknown schemes fail."""
    if not isinstance(spec, str) or not spec.strip():
        raise SourceError(f"SOURCE must be a non-empty string like {_examples()}, got {spec!r}")
    name, colon, arg = spec.partition(":")
    scheme = SCHEMES.get(name)
    if scheme is None or not colon:
        raise SourceError(f"SOURCE {spec!r}: unknown scheme {name!r}; expected one of {_examples()}")
    return scheme, arg


def is_source(spec: str) -> bool:
    """Whether ``spec`` names a scheme of the table (``"ros:..."``), not a plain path."""
    name, colon, _ = str(spec).partition(":")
    return bool(colon) and name in SCHEMES


def _examples() -> str:
    return ", ".join(s.syntax for s in SCHEMES.values())


def open_source(spec: str, *, repair_clock: bool = True, opener: Callable[[str, str], Source] | None = None) -> Source:
    """Open a SOURCE string. Raises ``SourceError`` (``MissingExtra`` when a library is missing).

    ``opener`` replaces the scheme module's ``open`` (a layer above this package opening what
    only it can read, as ``movin send`` does with recordings)."""
    scheme, arg = parse_source(spec)
    if opener is None:
        module = _import(scheme, spec)
        opener = getattr(module, "open", None)
        if not callable(opener):
            raise SourceError(f"{spec}: module {scheme.module} has no open(arg, name) function")
    try:
        source = opener(arg, spec)
    except ModuleNotFoundError as e:  # a library imported lazily inside open()
        raise _missing(scheme, spec, e) from None
    if repair_clock:
        from sensors.clock import ClockRepairedSource

        source = ClockRepairedSource(source)
    return source


def _import(scheme: Scheme, spec: str):
    try:
        return importlib.import_module(scheme.module)
    except ModuleNotFoundError as e:
        if e.name == scheme.module:
            raise SourceError(f"{spec}: the {scheme.name!r} source is not part of this build "
                              f"(no module {scheme.module})") from None
        raise _missing(scheme, spec, e) from None
    except ImportError as e:  # a library that is there but does not load (a broken binary wheel)
        raise SourceError(f"{spec}: cannot load {scheme.module}: {e}") from None


def _missing(scheme: Scheme, spec: str, error: ModuleNotFoundError) -> SourceError:
    missing = (error.name or "").split(".")[0]
    if missing.startswith(("sensors", "server", "sim", "model", "calibration")):
        return SourceError(f"{spec}: this build is incomplete: {error}")
    extra = VENDOR_LIBRARIES.get(missing) or scheme.extra or "sensors"
    return MissingExtra(spec, error.name or missing, extra)


def require(module: str, spec: str, extra: str):
    """Import a vendor library inside a source's ``open``, or raise ``MissingExtra`` naming ``extra``."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError:
        raise MissingExtra(spec, module, extra) from None


def skip_malformed(stats: SourceStats, reason: str) -> None:
    """Count one malformed packet or message; keep the first few reasons for the log."""
    stats.malformed += 1
    if len(stats.notes) < MAX_NOTES:
        stats.notes.append(reason)
