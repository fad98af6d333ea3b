"""SOURCE strings -> an opened ``Source``.

The strings are parsed by ``formats.sources.parse_source``, whose table (``SCHEMES``) names every
scheme, the module of this package that opens it, the pip extra its vendor library comes with
and the syntax a user types. Modules are imported only when their scheme is
opened, so a missing vendor library (or a missing module) fails that scheme alone, at once, with a
message naming the extra to install; every other scheme keeps working. Each module exposes
``open(arg: str, name: str) -> Source``, ``arg`` being the text after the scheme's colon and
``name`` the whole SOURCE string.

``open_source`` hands back the source with its timestamps repaired (``sensors.clock``): frames
leave this package on one monotonic clock whatever the device or file did.
"""

from __future__ import annotations

import importlib

from formats.sources import MissingExtra, Scheme, SourceError, parse_source
from sensors.base import Source

# Top-level names of the vendor libraries, so an ImportError of one of them is reported as the
# extra to install rather than as a bug.
VENDOR_LIBRARIES: dict[str, str] = {"rosbags": "ros", "pyrealsense2": "realsense", "ouster": "ouster"}


def open_source(spec: str, *, repair_clock: bool = True, paths: bool = False) -> Source:
    """Open a SOURCE string. Raises ``SourceError`` (``MissingExtra`` when a library is missing).

    ``paths``: a plain ``.npz`` or ``.mcap`` path is ``replay:PATH`` (``formats.sources.parse_source``)."""
    parsed = parse_source(spec, paths=paths)
    scheme, arg, spec = parsed.scheme, parsed.arg, parsed.text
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
    if missing.startswith(("sensors", "server", "sim", "model", "calibration", "formats")):
        return SourceError(f"{spec}: this build is incomplete: {error}")
    extra = VENDOR_LIBRARIES.get(missing) or scheme.extra or "sensors"
    return MissingExtra(spec, error.name or missing, extra)


def require(module: str, spec: str, extra: str):
    """Import a vendor library inside a source's ``open``, or raise ``MissingExtra`` naming ``extra``."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError:
        raise MissingExtra(spec, module, extra) from None
