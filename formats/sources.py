"""SOURCE strings, the one parser: ``scheme:argument``, or a plain session/recording path.

One table (``SCHEMES``) names every scheme, the ``sensors`` module that opens it (a name, imported
only when the scheme is opened, by ``sensors.registry``), the pip extra its vendor library comes
with and the syntax a user types. ``parse_source`` is what every command reads a SOURCE with:
``movin serve --source`` (where ``none`` means no source), ``movin send``, ``movin infer`` (where a
plain ``.npz`` session or ``.mcap`` recording path is a ``replay:`` source).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

NONE = "none"  # movin serve --source none: sensors connect over the ingest socket instead
REPLAY_SUFFIXES = (".npz", ".mcap")  # a session file, a recording


class SourceError(ValueError):
    """A SOURCE that cannot be opened; the message names it and why (a missing extra included)."""


class MissingExtra(SourceError):
    """The vendor library a source needs is not installed; the message names the pip extra."""

    def __init__(self, source: str, module: str, extra: str) -> None:
        super().__init__(f"{source}: needs the Python package {module!r}, which is not installed; "
                         f"install it with: pip install -e \".[{extra}]\" (or \".[sensors]\" for all)")
        self.module = module
        self.extra = extra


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
           "a `movin simulate` session file or a recording's raw frames, at their recorded timing"),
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


@dataclass(frozen=True)
class SourceSpec:
    """A parsed SOURCE: its scheme, the text after the colon, and the string as the user typed it."""

    scheme: Scheme
    arg: str
    text: str

    @property
    def is_recording(self) -> bool:
        """A ``replay:`` of a MOVIN recording (``.mcap``), which may carry its own calibration."""
        return self.scheme.name == "replay" and self.arg.endswith(".mcap")


def examples() -> str:
    return ", ".join(s.syntax for s in SCHEMES.values())


def parse_source(spec: str, *, paths: bool = False) -> SourceSpec:
    """``"ros:run.bag#/points"`` -> SourceSpec(the ros scheme, ``"run.bag#/points"``).

    ``paths``: a string that is no ``scheme:`` but ends in ``.npz`` or ``.mcap`` (or names an
    existing file of those) is read as ``replay:PATH``. Unknown schemes and empty arguments raise
    ``SourceError`` naming the syntax expected."""
    if not isinstance(spec, str) or not spec.strip():
        raise SourceError(f"SOURCE must be a non-empty string like {examples()}, got {spec!r}")
    name, colon, arg = spec.partition(":")
    scheme = SCHEMES.get(name) if colon else None
    if scheme is None and paths and Path(spec).suffix in REPLAY_SUFFIXES:
        return SourceSpec(SCHEMES["replay"], spec, spec)
    if scheme is None:
        what = "no such session or recording, and not a SOURCE" if paths and not colon else f"unknown scheme {name!r}"
        raise SourceError(f"SOURCE {spec[:200]!r}: {what}; expected one of {examples()}")
    if not arg and scheme.name in ("sim", "replay"):
        raise SourceError(f"SOURCE {spec!r}: expected {scheme.syntax}")
    return SourceSpec(scheme, arg, spec)


def is_source(spec: str) -> bool:
    """Whether ``spec`` names a scheme of the table (``"ros:..."``), not a plain path."""
    name, colon, _ = str(spec).partition(":")
    return bool(colon) and name in SCHEMES
