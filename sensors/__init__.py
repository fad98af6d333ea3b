"""Sensors in: devices and recordings as frames of points in the sensor frame (``sensors.base``).

``open_source("ros:run.bag#/points")`` opens any SOURCE string of ``sensors.registry.SCHEMES``;
the same strings work in ``movin serve --source``, ``movin infer`` and ``movin send``
(docs/sensors.md). This package sits below the server: it imports nothing of ``server`` or FastAPI
(``sensors.send``, the ``movin send`` command, uses the wire encoder of ``server.protocol``).
"""

from sensors.base import MissingExtra, SensorFrame, Source, SourceError, SourceStats
from sensors.registry import SCHEMES, Scheme, is_source, open_source, parse_source, skip_malformed

__all__ = [
    "SCHEMES", "MissingExtra", "Scheme", "SensorFrame", "Source", "SourceError", "SourceStats", "is_source",
    "open_source", "parse_source", "skip_malformed",
]
