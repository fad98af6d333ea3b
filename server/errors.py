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
