"""``LiveTracker``: the per-frame data path of one sensor, the same object in every command.

``step(s_points, timestamp) -> FrameResult`` runs, timed per stage:

- ``segment``: ``calibration.segment.Segmenter``: sensor -> world, background subtraction, the
  person's cluster, 256 sampled points;
- ``model``: the ``Estimator`` (``model.runtime.PoseEstimator`` keeps the point history t, t-5,
  ... t-20 and the previous pose it is conditioned on);
- ``smooth``: a ``PoseFilter``, the One Euro filter (``model.smoothing.PoseSmoother``);
- ``ik``: a ``PoseFilter``, the foot-contact IK (``model.ik.FootContactIK``);

and the rule for losing and finding the person (``lost_after``): through fewer than
``lost_after`` frames in a row without the person the tracker coasts (the estimator steps with no
valid points, so a one- or two-frame segmentation dropout keeps the stream and the history's timing
intact); the ``lost_after``-th miss still coasts, then loses the person and resets the history (the
next person starts afresh), and frames give no pose until a person is found again. Before the first
person after a reset there is nothing to coast on.

The live server's session (``server.session``) adds only its thread, queue and outputs; ``movin
infer``, ``movin evaluate``, ``movin bench`` and the recorder's re-solve run this object frame by
frame, so their poses are the live poses.

Threads: ``step`` runs on one thread. ``set_calibration`` and ``reset`` may be called from any
thread: the calibration and its segmenter are swapped in as one, and what they reset is applied by
the stepping thread before its next step, never under its feet. Each result carries the
calibration it was segmented with.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from model.pose import PoseFrame
from tracker.seams import Estimator, PoseFilter, Segmenter, SegmenterFactory

if TYPE_CHECKING:
    from calibration.segment import Segmentation
    from calibration.store import Calibration
    from model.bodyscale import BodyScale

LOST_AFTER = 3  # frames without a person before the tracker loses them (Settings.lost_after)


@dataclass(frozen=True)
class FrameResult:
    """One frame after the tracker, as every output sees it. Its arrays are read-only once published."""

    sensor: str
    seq: int  # per-sensor ingest counter; gaps mean frames dropped before processing
    timestamp: float  # the ingest frame's timestamp (seconds), echoed unchanged
    s_points: np.ndarray  # (N, 3) float32 raw returns, sensor frame (x fwd, y left, z up)
    w_points: np.ndarray | None  # (N, 3) float32 world frame (thinned: (M, 3), see examined); None uncalibrated
    foreground: np.ndarray | None  # (N,) bool person mask; None when not segmented
    pose: PoseFrame | None  # None when no person is tracked or the sensor is not calibrated
    latency_ms: dict[str, float]  # per stage ("segment", "model", "smooth", "ik"; the session adds "queue", "total")
    state: str  # "uncalibrated", "tracking" or "lost" (the server's session: its own state)
    received: float = field(default=0.0, compare=False)  # time.perf_counter() at ingest
    found: bool = False  # the segmenter found a person in this frame
    reason: str = ""  # why not ("ok" when found)
    calibration: Calibration | None = field(default=None, compare=False)  # the one in force for this frame
    examined: np.ndarray | None = None  # (M,) frame indices of a thinned frame's w_points rows (Segmentation.examined)


def _reset(stage: Estimator | PoseFilter | None) -> None:
    if stage is not None and callable(getattr(stage, "reset", None)):
        stage.reset()


class LiveTracker:
    """Segmentation + estimator + smoothing + IK + the lost/found rule, for one sensor."""

    def __init__(self, estimator: Estimator, *, ik: PoseFilter | None = None, smoother: PoseFilter | None = None,
                 segmenter_factory: SegmenterFactory | None = None, lost_after: int = LOST_AFTER,
                 calibration: Calibration | None = None, sensor: str = "", body_scale: BodyScale | None = None) -> None:
        if isinstance(lost_after, bool) or not isinstance(lost_after, int) or lost_after < 1:
            raise ValueError(f"LiveTracker: lost_after must be an integer >= 1, got {lost_after!r}")
        self.estimator = estimator
        # An estimator whose step takes the frame's timestamp picks its history by time (issue 16)
        self._timed = "timestamp" in inspect.signature(estimator.step).parameters
        self.ik = ik
        self.smoother = smoother
        self.body_scale = body_scale  # the network's body sized to the person's cloud (model.bodyscale)
        self.lost_after = lost_after
        self.sensor = sensor
        if segmenter_factory is None:
            from calibration.segment import Segmenter as _Segmenter

            segmenter_factory = _Segmenter
        self._segmenter_factory = segmenter_factory
        # (calibration, segmenter), swapped as one so that a frame never mixes two calibrations
        self._current: tuple[Calibration | None, Segmenter | None] = (None, None)
        self._history_reset = True  # reset the estimator and filters before the next model step
        self._rule_reset = True  # forget the misses and the loss before the next frame
        self._seen = False  # a person was found since the last reset: coasting is meaningful
        self.misses = 0
        self.lost = False
        self.steps = 0
        if calibration is not None:
            self.set_calibration(calibration)

    # --- control (any thread) -----------------------------------------------------------------

    @property
    def calibration(self) -> Calibration | None:
        return self._current[0]

    def set_calibration(self, calibration: Calibration | None) -> None:
        """Run on ``calibration`` from the next frame (None: stop segmenting); a fresh start."""
        segmenter = None if calibration is None else self._segmenter_factory(calibration)
        self._current = (calibration, segmenter)
        self._rule_reset = True
        self.reset()

    def reset(self) -> None:
        """Forget the pose history (a new person, a new calibration); applied before the next step."""
        self._seen = False
        self._history_reset = True

    # --- the data path (one thread) -----------------------------------------------------------

    def step(self, s_points: np.ndarray, timestamp: float, *, estimate: bool = True) -> FrameResult:
        """One frame of (N, 3) sensor points -> world points, person mask and (if ``estimate``) pose.

        ``estimate`` False segments only (a sensor being calibrated); the lost/found rule then
        counts nothing.
        """
        calibration, segmenter = self._current
        self.steps += 1
        if segmenter is None:
            return FrameResult(self.sensor, self.steps - 1, float(timestamp), s_points, None, None, None, {},
                               "uncalibrated", reason="not calibrated")
        t0 = time.perf_counter()
        seg = segmenter.apply(s_points)
        latency = {"segment": (time.perf_counter() - t0) * 1e3}
        pose = self.track(seg, latency, timestamp=float(timestamp)) if estimate else None
        return FrameResult(
            self.sensor, self.steps - 1, float(timestamp), s_points,
            np.asarray(seg.world_points, dtype=np.float32), np.asarray(seg.foreground, dtype=bool), pose, latency,
            "lost" if self.lost else "tracking", found=bool(seg.found), reason=str(seg.reason),
            calibration=calibration, examined=getattr(seg, "examined", None),
        )

    def track(self, seg: Segmentation, latency: dict[str, float] | None = None, *,
              timestamp: float | None = None) -> PoseFrame | None:
        """The pose of one segmented frame under the lost/found rule (the part of ``step`` after
        segmentation; ``movin evaluate`` segments each clip once for all its rows and calls this).
        Stage times go into ``latency`` if given; ``timestamp`` (s, the sensor's) goes to an
        estimator that keeps its history by time (None: it counts steps)."""
        if self._rule_reset:
            self._rule_reset = False
            self.misses, self.lost = 0, False
        found = bool(seg.found)
        coast = self._seen and not self.lost
        pose = self._estimate(seg, {} if latency is None else latency, timestamp) if found or coast else None
        if found:
            self.misses, self.lost = 0, False
        else:
            self.misses += 1
            if not self.lost and self.misses >= self.lost_after:
                self.lost = True
                self.reset()  # the next person starts from a fresh pose history
        return pose

    def _estimate(self, seg: Segmentation, latency: dict[str, float], timestamp: float | None) -> PoseFrame:
        t1 = time.perf_counter()
        if self._history_reset:
            self._history_reset = False
            for stage in (self.estimator, self.body_scale, self.smoother, self.ik):
                _reset(stage)
        if self._timed and timestamp is not None:  # the sensor's time (s): history at fixed times back
            pose = self.estimator.step(seg.sampled, seg.valid, timestamp=timestamp)
        else:
            pose = self.estimator.step(seg.sampled, seg.valid)
        if self.body_scale is not None:
            pose = self.body_scale.apply(pose, seg.sampled, seg.valid)
        self._seen = self._seen or bool(seg.found)
        t2 = time.perf_counter()
        latency["model"] = (t2 - t1) * 1e3
        if self.smoother is not None:
            pose = self.smoother.apply(pose)
            t3 = time.perf_counter()
            latency["smooth"] = (t3 - t2) * 1e3
            t2 = t3
        if self.ik is not None:
            pose = self.ik.apply(pose)
            latency["ik"] = (time.perf_counter() - t2) * 1e3
        return pose

    def run(self, frames: Iterable[np.ndarray], timestamps: Iterable[float] | None = None, *,
            rate_hz: float = 0.0, clock: Callable[[], float] = time.perf_counter,
            sleep: Callable[[float], None] = time.sleep) -> Iterator[FrameResult]:
        """``step`` over a sequence of frames, causally; each result's latency gains ``total``.

        ``rate_hz`` > 0 paces the frames as a sensor sends them (frame k starts at k / rate_hz, the
        machine idle in between); 0 runs them back to back. Timestamps default to k / 20 s.
        """
        stamps = iter(timestamps) if timestamps is not None else None
        t_start = clock()
        for k, s_points in enumerate(frames):
            if rate_hz > 0:
                wait = t_start + k / rate_hz - clock()
                if wait > 0:
                    sleep(wait)
            t = next(stamps) if stamps is not None else k / 20.0
            t0 = clock()
            result = self.step(s_points, t)
            result.latency_ms["total"] = (clock() - t0) * 1e3
            yield result


def make_smoother(estimator: Estimator, config: object | None = None) -> PoseFilter:
    """The One Euro pose filter for this estimator's skeleton (``model.smoothing``)."""
    from model.smoothing import PoseSmoother, SmoothingConfig

    return PoseSmoother(estimator.skeleton, config if isinstance(config, SmoothingConfig) else SmoothingConfig())


def load_estimator(checkpoint: str | None, **options: object) -> tuple[Estimator, PoseFilter]:
    """The shipped (or given) model and its foot-contact IK, rebuilt from the checkpoint alone."""
    from model.ik import FootContactIK
    from model.runtime import PoseEstimator

    estimator = PoseEstimator.from_checkpoint(checkpoint, **options)
    return estimator, FootContactIK(estimator.skeleton)


def build_tracker(estimator: Estimator, *, ik: bool | PoseFilter = True, smoothing: object = True,
                  lost_after: int = LOST_AFTER, calibration: Calibration | None = None,
                  sensor: str = "", body_scale: bool = True) -> LiveTracker:
    """A tracker with the usual stages: ``ik`` True builds the foot-contact IK for the estimator's
    skeleton (or pass one, or False); ``smoothing`` True / a ``SmoothingConfig`` builds the One Euro
    filter (False / None: raw poses); ``body_scale`` sizes the estimator's body to the cloud
    (``model.bodyscale``; off for an estimator that sizes itself, such as the baseline)."""
    if ik is True:
        from model.ik import FootContactIK

        ik_stage: PoseFilter | None = FootContactIK(estimator.skeleton)
    else:
        ik_stage = ik or None
    smoother = None if smoothing is False or smoothing is None else \
        make_smoother(estimator, None if smoothing is True else smoothing)
    return LiveTracker(estimator, ik=ik_stage, smoother=smoother, lost_after=lost_after,
                       calibration=calibration, sensor=sensor,
                       body_scale=make_body_scale(estimator) if body_scale else None)


def make_body_scale(estimator: Estimator) -> BodyScale:
    from model.bodyscale import BodyScale

    return BodyScale(estimator.skeleton)
