"""``LiveTracker``: the per-frame data path of one sensor, the same object in every command.

``step(s_points, timestamp) -> FrameResult`` runs, timed per stage:

- ``segment``: ``calibration.segment.Segmenter.segment``, a pure step: sensor -> world,
  background subtraction, every person-sized cluster, given the priors of the people followed;
- the people rule (``tracker.people.PeopleRule``): identities, association by predicted position
  and size, coasting, ``enter`` / ``leave``, at most ``max_people`` followed (the rest counted);
- then, per person, their own pipeline: 256 points sampled from their cluster (their own seeded
  generator), ``model``: the ``Estimator`` (``model.runtime.PoseEstimator`` keeps the point
  history t, t-5, ... t-20 and the previous pose it is conditioned on), its body scale,
  ``smooth``: a ``PoseFilter``, the One Euro filter (``model.smoothing.PoseSmoother``), ``ik``: a
  ``PoseFilter``, the foot-contact IK (``model.ik.FootContactIK``). The first person's pipeline
  is made of the stages given; the others are forks of them (``Estimator.fork`` where there is
  one, a deep copy otherwise).

The rule for losing and finding a person (``lost_after``, the only one): through fewer than
``lost_after`` frames in a row without them the person coasts (their estimator steps with no valid
points, so a one- or two-frame segmentation dropout keeps the stream and the history's timing
intact); the ``lost_after``-th miss still coasts, then the person leaves and their pipeline is
free (the next person starts afresh); a person hidden behind another coasts longer
(``tracker.people``). The sensor is ``lost`` after ``lost_after`` frames in a row
with no one found. ``reset`` forgets everyone: after it, a person gets the poses a fresh tracker
gives.

The live server's session (``server.session``) adds only its thread, queue and outputs; ``movin
infer``, ``movin evaluate``, ``movin bench`` and the recorder's re-solve run this object frame by
frame, so their poses are the live poses.

Threads: ``step`` runs on one thread. ``set_calibration`` and ``reset`` may be called from any
thread: the calibration and its segmenter are swapped in as one, and what they reset is applied by
the stepping thread before its next step, never under its feet. Each result carries the
calibration it was segmented with.
"""

from __future__ import annotations

import copy
import inspect
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from calibration.segment import PeopleSegmentation, sample_points
from model.pose import PoseFrame
from tracker.people import Association, PeopleRule
from tracker.seams import Estimator, PoseFilter, Segmenter, SegmenterFactory

if TYPE_CHECKING:
    from calibration.segment import Segmentation
    from calibration.store import Calibration
    from model.bodyscale import BodyScale

LOST_AFTER = 3  # frames without a person before the tracker loses them (Settings.lost_after)
MAX_PEOPLE = 1  # people followed per sensor by default in the offline commands (the server: Settings.max_people)


@dataclass(frozen=True)
class PersonResult:
    """One person in one frame: ``person`` their id (from 1, never reused until a reset),
    ``state`` "tracking" (found in this frame) or "coasting", their ``pose``, ``centroid`` (3,)
    world when found (None coasting)."""

    person: int
    state: str
    pose: PoseFrame | None
    centroid: np.ndarray | None = None


@dataclass(frozen=True)
class FrameResult:
    """One frame after the tracker, as every output sees it. Its arrays are read-only once published."""

    sensor: str
    seq: int  # per-sensor ingest counter; gaps mean frames dropped before processing
    timestamp: float  # the ingest frame's timestamp (seconds), echoed unchanged
    s_points: np.ndarray  # (N, 3) float32 raw returns, sensor frame (x fwd, y left, z up)
    w_points: np.ndarray | None  # (N, 3) float32 world frame (thinned: (M, 3), see examined); None uncalibrated
    foreground: np.ndarray | None  # (N,) bool the people's returns; None when not segmented
    pose: PoseFrame | None  # the first person's (lowest id); None when no one is tracked or uncalibrated
    latency_ms: dict[str, float]  # per stage ("segment", "model", "smooth", "ik"; the session adds "queue", "total")
    state: str  # "uncalibrated", "tracking" or "lost" (the server's session: its own state)
    received: float = field(default=0.0, compare=False)  # time.perf_counter() at ingest
    found: bool = False  # the segmenter found a person in this frame
    reason: str = ""  # why not ("ok" when found)
    calibration: Calibration | None = field(default=None, compare=False)  # the one in force for this frame
    examined: np.ndarray | None = None  # (M,) frame indices of a thinned frame's w_points rows (Segmentation.examined)
    people: tuple[PersonResult, ...] = ()  # everyone followed in this frame, by id
    events: tuple[tuple[str, int], ...] = ()  # ("enter" | "leave", person id) of this frame
    extra_people: int = 0  # person-sized clusters beyond max_people: counted, not followed
    labels: np.ndarray | None = None  # (N,) int32: the id of the person each return belongs to, 0 none


def _reset(stage: Estimator | PoseFilter | BodyScale | None) -> None:
    if stage is not None and callable(getattr(stage, "reset", None)):
        stage.reset()


def fork(stage):
    """A copy of a pipeline stage for another person: ``stage.fork()`` where it has one (the
    shipped estimator shares its network), else a deep copy."""
    if stage is None:
        return None
    make = getattr(stage, "fork", None)
    return make() if callable(make) else copy.deepcopy(stage)


class _Pipeline:
    """One person's stages (estimator, body scale, smoother, IK) and their sampling generator."""

    def __init__(self, estimator: Estimator, body_scale: BodyScale | None, smoother: PoseFilter | None,
                 ik: PoseFilter | None) -> None:
        self.estimator, self.body_scale, self.smoother, self.ik = estimator, body_scale, smoother, ik
        self.timed = "timestamp" in inspect.signature(estimator.step).parameters
        self.rng = np.random.default_rng(0)

    def start(self, seed: int) -> None:
        """A fresh person: every stage reset, the sampling restarted."""
        for stage in (self.estimator, self.body_scale, self.smoother, self.ik):
            _reset(stage)
        self.rng = np.random.default_rng(seed)

    def estimate(self, sampled: np.ndarray, valid: np.ndarray, latency: dict[str, float],
                 timestamp: float | None) -> PoseFrame:
        t1 = time.perf_counter()
        if self.timed and timestamp is not None:  # the sensor's time (s): history at fixed times back
            pose = self.estimator.step(sampled, valid, timestamp=timestamp)
        else:
            pose = self.estimator.step(sampled, valid)
        if self.body_scale is not None:
            pose = self.body_scale.apply(pose, sampled, valid)
        t2 = time.perf_counter()
        latency["model"] = latency.get("model", 0.0) + (t2 - t1) * 1e3
        if self.smoother is not None:
            pose = self.smoother.apply(pose)
            t3 = time.perf_counter()
            latency["smooth"] = latency.get("smooth", 0.0) + (t3 - t2) * 1e3
            t2 = t3
        if self.ik is not None:
            pose = self.ik.apply(pose)
            latency["ik"] = latency.get("ik", 0.0) + (time.perf_counter() - t2) * 1e3
        return pose


class LiveTracker:
    """Segmentation + the people rule + a pose pipeline per person, for one sensor."""

    def __init__(self, estimator: Estimator, *, ik: PoseFilter | None = None, smoother: PoseFilter | None = None,
                 segmenter_factory: SegmenterFactory | None = None, lost_after: int = LOST_AFTER,
                 calibration: Calibration | None = None, sensor: str = "", body_scale: BodyScale | None = None,
                 max_people: int = MAX_PEOPLE) -> None:
        if isinstance(lost_after, bool) or not isinstance(lost_after, int) or lost_after < 1:
            raise ValueError(f"LiveTracker: lost_after must be an integer >= 1, got {lost_after!r}")
        if isinstance(max_people, bool) or not isinstance(max_people, int) or not 1 <= max_people <= 64:
            raise ValueError(f"LiveTracker: max_people must be an integer in 1..64, got {max_people!r}")
        self.estimator = estimator
        self.ik = ik
        self.smoother = smoother
        self.body_scale = body_scale  # the network's body sized to the person's cloud (model.bodyscale)
        self.lost_after = lost_after
        self.max_people = max_people
        self.sensor = sensor
        if segmenter_factory is None:
            from calibration.segment import Segmenter as _Segmenter

            segmenter_factory = _Segmenter
        self._segmenter_factory = segmenter_factory
        # (calibration, segmenter), swapped as one so that a frame never mixes two calibrations
        self._current: tuple[Calibration | None, Segmenter | None] = (None, None)
        self.rule = PeopleRule(lost_after=lost_after, max_people=max_people)
        self._slots: list[_Pipeline] = []  # slot 0 is made of the stages given, the others are forks
        self._pipes: dict[int, _Pipeline] = {}  # person id -> their pipeline
        self._rule_reset = True  # forget everyone, the misses and the loss before the next frame
        self.misses = 0  # frames in a row with no one found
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

    def reset(self) -> None:
        """Forget everyone (a new calibration, a replay that starts over); applied before the
        next step: the next person gets the poses a fresh tracker gives."""
        self._rule_reset = True

    @property
    def people(self) -> tuple[int, ...]:
        """The ids followed after the last frame."""
        return tuple(p.id for p in self.rule.people)

    # --- the data path (one thread) -----------------------------------------------------------

    def _apply_reset(self) -> None:
        self._rule_reset = False
        self.rule.reset()
        self.rule.max_jump = float(self._config("max_jump", self.rule.max_jump))
        calibration = self._current[0]
        T = getattr(calibration, "T_world_sensor", None)
        self.rule.sensor_xz = np.zeros(2) if T is None else np.asarray(T, dtype=np.float64)[[0, 2], 3]
        self._pipes.clear()
        self.misses, self.lost = 0, False

    def _config(self, name: str, default):
        segmenter = self._current[1]
        return getattr(getattr(segmenter, "config", None), name, default)

    def step(self, s_points: np.ndarray, timestamp: float, *, estimate: bool = True) -> FrameResult:
        """One frame of (N, 3) sensor points -> world points, the people's masks and (if
        ``estimate``) poses.

        ``estimate`` False segments only (a sensor being calibrated); the rule then counts nothing.
        """
        calibration, segmenter = self._current
        self.steps += 1
        if segmenter is None:
            return FrameResult(self.sensor, self.steps - 1, float(timestamp), s_points, None, None, None, {},
                               "uncalibrated", reason="not calibrated")
        if self._rule_reset:
            self._apply_reset()
        t0 = time.perf_counter()
        seg = segmenter.segment(s_points, self.rule.priors() if estimate else ())
        latency = {"segment": (time.perf_counter() - t0) * 1e3}
        people: tuple[PersonResult, ...] = ()
        events: tuple[tuple[str, int], ...] = ()
        extra = 0
        labels = None
        if estimate:
            assoc = self.rule.update(seg)
            people = self._pose_people(seg, assoc, latency, float(timestamp))
            events, extra = assoc.events, assoc.extra
            labels = np.zeros(seg.n_returns, dtype=np.int32)
            for person, j in assoc.matches:
                if j >= 0 and len(seg.people[j].rows):
                    rows = seg.people[j].rows
                    labels[rows if seg.examined is None else seg.examined[rows]] = person.id
            foreground = labels > 0
        else:
            foreground = seg.foreground()
        first = next((p.pose for p in people if p.pose is not None), None)
        return FrameResult(
            self.sensor, self.steps - 1, float(timestamp), s_points,
            np.asarray(seg.world_points, dtype=np.float32), foreground, first, latency,
            "lost" if self.lost else "tracking", found=bool(seg.found), reason=str(seg.reason),
            calibration=calibration, examined=seg.examined, people=people, events=events, extra_people=extra,
            labels=labels,
        )

    def track(self, seg: Segmentation, latency: dict[str, float] | None = None, *,
              timestamp: float | None = None) -> PoseFrame | None:
        """The first person's pose of one frame that a ``Segmenter.apply`` segmented (its one
        person, its sample), under the same rule as ``step`` (``movin evaluate`` segments each
        clip once for all its rows and calls this). Stage times go into ``latency`` if given;
        ``timestamp`` (s, the sensor's) goes to an estimator that keeps its history by time (None:
        it counts steps)."""
        if self._rule_reset:
            self._apply_reset()
        people = PeopleSegmentation.of(seg)
        result = self._pose_people(people, self.rule.update(people), {} if latency is None else latency, timestamp)
        return next((p.pose for p in result if p.pose is not None), None)

    def _pose_people(self, seg: PeopleSegmentation, assoc: Association, latency: dict[str, float],
                     timestamp: float | None) -> tuple[PersonResult, ...]:
        """Each person's pose (their pipeline; coasting: no points), the sensor's misses and loss."""
        n_points = int(self._config("n_points", 256))
        results = []
        any_found = False
        for person, j in sorted(assoc.matches, key=lambda m: m[0].id):
            pipe = self._pipes.get(person.id)
            if pipe is None:
                pipe = self._pipes[person.id] = self._take_pipeline()
                pipe.start(int(self._config("seed", 0)))
            if j >= 0:
                cluster = seg.people[j]
                if cluster.sampled is not None:
                    sampled, valid = cluster.sampled, cluster.valid
                else:
                    sampled, valid = sample_points(cluster.g_points, n_points, pipe.rng)
                any_found = True
            else:
                cluster = None
                sampled, valid = np.zeros((n_points, 3), np.float32), np.zeros(n_points, dtype=bool)
            pose = pipe.estimate(sampled, valid, latency, timestamp)
            results.append(PersonResult(person.id, "tracking" if cluster is not None else "coasting", pose,
                                        None if cluster is None else np.asarray(cluster.centroid, dtype=np.float64)))
        for person_id in assoc.left:
            self._pipes.pop(person_id, None)
        if any_found:
            self.misses, self.lost = 0, False
        else:
            self.misses += 1
            if self.misses >= self.lost_after:
                self.lost = True
        return tuple(results)

    def _take_pipeline(self) -> _Pipeline:
        """A free pipeline, the lowest slot first; a new fork of the first when all are taken."""
        if not self._slots:
            self._slots.append(_Pipeline(self.estimator, self.body_scale, self.smoother, self.ik))
        busy = {id(p) for p in self._pipes.values()}
        for pipe in self._slots:
            if id(pipe) not in busy:
                return pipe
        base = self._slots[0]
        pipe = _Pipeline(fork(base.estimator), fork(base.body_scale), fork(base.smoother), fork(base.ik))
        self._slots.append(pipe)
        return pipe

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
                  sensor: str = "", body_scale: bool = True, max_people: int = MAX_PEOPLE) -> LiveTracker:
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
                       calibration=calibration, sensor=sensor, max_people=max_people,
                       body_scale=make_body_scale(estimator) if body_scale else None)


def make_body_scale(estimator: Estimator) -> BodyScale:
    from model.bodyscale import BodyScale

    return BodyScale(estimator.skeleton)
