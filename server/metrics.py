"""Prometheus metrics in the text exposition format (version 0.0.4), without a client library.

Counters and histograms are updated from the pipeline threads and the event loop under one lock;
gauges that describe live state (clients connected, session state) are read at scrape time from
collector callbacks, so they can never drift from the truth.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.015, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)

Labels = tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class MetricInfo:
    name: str
    kind: str  # "counter" | "gauge" | "histogram"
    help: str


METRICS = {
    m.name: m
    for m in (
        MetricInfo("movin_frames_in_total", "counter", "Ingest frames accepted, per sensor."),
        MetricInfo("movin_frames_processed_total", "counter", "Frames that went through the pipeline."),
        MetricInfo("movin_frames_dropped_total", "counter",
                   "Frames dropped before the pipeline: reason=queue (inference behind, oldest "
                   "dropped), rate (ingest rate limit or JSON budget), invalid (malformed frame)."),
        MetricInfo("movin_poses_total", "counter", "Pose frames produced (a person was found)."),
        MetricInfo("movin_pipeline_errors_total", "counter", "Frames whose pipeline raised."),
        MetricInfo("movin_client_frames_sent_total", "counter", "Pose messages sent to WebSocket clients."),
        MetricInfo("movin_client_frames_dropped_total", "counter",
                   "Pose messages dropped for WebSocket clients that read too slowly."),
        MetricInfo("movin_frames_repaired_total", "counter",
                   "Ingest frames changed before the pipeline: reason=timestamp (not after the sensor's "
                   "previous one: moved just after it), points (coordinates beyond max_coordinate_m: dropped)."),
        MetricInfo("movin_recording_failures_total", "counter",
                   "Recordings that failed while writing (disk full, I/O error), per sensor."),
        MetricInfo("movin_origin_refused_total", "counter",
                   "Browser requests refused for their Origin: kind=websocket|write."),
        MetricInfo("movin_sessions_evicted_total", "counter",
                   "Sessions of departed sensors closed after session_idle_s without frames."),
        MetricInfo("movin_clients_stalled_total", "counter",
                   "Stream clients (kind=pose|points) closed because a message waited client_timeout_s."),
        MetricInfo("movin_stage_latency_seconds", "histogram",
                   "Per-stage latency: queue, segment, model, ik; total is ingest receipt to fan-out; "
                   "sent is ingest receipt to the pose written to a client's socket (one per client)."),
        MetricInfo("movin_clients", "gauge", "Connected WebSocket clients, per sensor and kind."),
        MetricInfo("movin_session_state", "gauge", "1 for the session's current state."),
        MetricInfo("movin_session_queue_depth", "gauge", "Frames waiting for the pipeline."),
        MetricInfo("movin_uptime_seconds", "gauge", "Seconds since the server started."),
        MetricInfo("movin_data_free_bytes", "gauge", "Free bytes on the data directory's filesystem."),
    )
}


def labels(**kv: str) -> Labels:
    return tuple(sorted((k, str(v)) for k, v in kv.items()))


def _fmt_labels(lab: Labels, extra: tuple[tuple[str, str], ...] = ()) -> str:
    items = lab + extra
    if not items:
        return ""
    def esc(v: str) -> str:
        return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')
    return "{" + ",".join(f'{k}="{esc(v)}"' for k, v in items) + "}"


def _fmt_value(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(float(v)) if not float(v).is_integer() else str(int(v))


class _Histogram:
    __slots__ = ("counts", "sum", "count")

    def __init__(self) -> None:
        self.counts = [0] * len(LATENCY_BUCKETS_S)
        self.sum = 0.0
        self.count = 0

    def observe(self, value: float) -> None:
        for i, edge in enumerate(LATENCY_BUCKETS_S):
            if value <= edge:
                self.counts[i] += 1
                break
        self.sum += value
        self.count += 1


Collector = Callable[[], Iterable[tuple[str, Labels, float]]]


class Metrics:
    """Thread-safe counters and histograms plus scrape-time gauge collectors."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counters: dict[tuple[str, Labels], float] = {}
        self._histograms: dict[tuple[str, Labels], _Histogram] = {}
        self._collectors: list[Collector] = []

    def _check(self, name: str, kind: str) -> None:
        info = METRICS.get(name)
        if info is None or info.kind != kind:
            raise KeyError(f"metrics: {name!r} is not a declared {kind}")

    def inc(self, name: str, lab: Labels = (), n: float = 1.0) -> None:
        self._check(name, "counter")
        with self._lock:
            self._counters[(name, lab)] = self._counters.get((name, lab), 0.0) + n

    def observe(self, name: str, lab: Labels, value: float) -> None:
        self._check(name, "histogram")
        with self._lock:
            h = self._histograms.get((name, lab))
            if h is None:
                h = self._histograms[(name, lab)] = _Histogram()
            h.observe(value)

    def counter(self, name: str, lab: Labels = ()) -> float:
        with self._lock:
            return self._counters.get((name, lab), 0.0)

    def add_collector(self, collector: Collector) -> None:
        """``collector()`` yields (gauge name, labels, value) at every scrape."""
        self._collectors.append(collector)

    def render(self) -> str:
        with self._lock:
            counters = dict(self._counters)
            hists = {k: (list(h.counts), h.sum, h.count) for k, h in self._histograms.items()}
        gauges: dict[tuple[str, Labels], float] = {}
        for collect in self._collectors:
            for name, lab, value in collect():
                self._check(name, "gauge")
                gauges[(name, lab)] = float(value)
        by_name: dict[str, list[str]] = {}
        for (name, lab), v in sorted(counters.items()):
            by_name.setdefault(name, []).append(f"{name}{_fmt_labels(lab)} {_fmt_value(v)}")
        for (name, lab), v in sorted(gauges.items()):
            by_name.setdefault(name, []).append(f"{name}{_fmt_labels(lab)} {_fmt_value(v)}")
        for (name, lab), (counts, total, n) in sorted(hists.items()):
            lines = by_name.setdefault(name, [])
            cumulative = 0
            for edge, c in zip(LATENCY_BUCKETS_S, counts, strict=True):
                cumulative += c
                lines.append(f"{name}_bucket{_fmt_labels(lab, (('le', repr(edge)),))} {cumulative}")
            lines.append(f"{name}_bucket{_fmt_labels(lab, (('le', '+Inf'),))} {n}")
            lines.append(f"{name}_sum{_fmt_labels(lab)} {_fmt_value(total)}")
            lines.append(f"{name}_count{_fmt_labels(lab)} {n}")
        out: list[str] = []
        for name, info in METRICS.items():
            out.append(f"# HELP {name} {info.help}")
            out.append(f"# TYPE {name} {info.kind}")
            out.extend(by_name.get(name, []))
        return "\n".join(out) + "\n"
