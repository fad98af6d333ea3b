"""Domain errors of the server's own objects (recordings, sensors), free of HTTP.

The app (``server.app``) maps them to statuses in one table (``HTTP_STATUS``); the objects that raise
them (``server.recordings.Recordings``) know nothing about HTTP.
"""

from __future__ import annotations


class NotFound(LookupError):
    """No such sensor or recording (404)."""


class Conflict(RuntimeError):
    """The request conflicts with what is running now: already recording, not recording (409)."""


class Failed(RuntimeError):
    """The operation ran and failed on the server's side: a recording that could not be written (500)."""


class InsufficientStorage(RuntimeError):
    """The data disk has no room for what was asked: a recording, a calibration (507)."""


NO_SPACE_ERRNOS = frozenset({28, 122})  # ENOSPC, EDQUOT


def storage_error(what: str, error: OSError, *, free: str | None = None) -> Exception:
    """A domain error for an ``OSError`` while writing ``what``: ``InsufficientStorage`` when the
    disk (or the quota) is full, else ``Failed``; the message names what, why and the free space."""
    why = error.strerror or type(error).__name__
    where = f" ({free})" if free else ""
    if error.errno in NO_SPACE_ERRNOS:
        return InsufficientStorage(f"{what}: {why}{where}")
    return Failed(f"{what}: {why}{where}")
