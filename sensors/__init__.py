"""Sensors in: devices and recordings as frames of points in the sensor frame (``sensors.base``).

``open_source("ros:run.bag#/points")`` opens any SOURCE string (``formats.sources.SCHEMES``, which
also holds the parser and ``SourceError``); the same strings work in ``movin serve --source``,
``movin infer`` and ``movin send`` (docs/sensors.md). This package sits below the server and
imports nothing of it or of FastAPI (``sensors.send``, the ``movin send`` command, speaks the wire
protocol of ``formats.protocol``).
"""

from sensors.base import SensorFrame, Source, SourceStats, skip_malformed
from sensors.registry import open_source

__all__ = ["SensorFrame", "Source", "SourceStats", "open_source", "skip_malformed"]
