"""The per-frame pipeline of one sensor and the calibrations it runs on.

``Pipeline.process(s_points)`` is the live path, timed per stage:

- ``segment``: ``calibration.segment.Segmenter``: sensor -> world, background subtraction, the
  person's cluster, 256 sampled points;
- ``model``: ``model.runtime.PoseEstimator.step`` (the estimator keeps the point history t, t-5, ...
  t-20 and the previous pose it is conditioned on); a short dropout of the person (fewer than
  ``Settings.lost_after`` frames) still steps it, with no valid points ("coasting");
- ``smooth``: ``model.smoothing.PoseSmoother``, a One Euro filter on the rotations and the root
  (``Settings.smoothing``, on by default);
- ``ik``: ``model.ik.FootContactIK`` locks planted feet.

It runs on the session's worker thread only. ``set_calibration`` and ``reset`` may be called from
any thread: the new segmenter is built by the caller and swapped in atomically, and the estimator is
reset by the worker before its next step, never under its feet.

``Calibrator`` owns the calibration files: one ``<sensor>.json`` (+ background ``.npz``) per sensor
under the data folder (``calibration.store``), fitted from captured frames or replaced over REST.
"""

from __future__ import annotations

import inspect
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class Dropout:
    """The live rule for a person who drops out of view, shared by the session (``server.session``)
    and ``movin evaluate`` (``server.offline``), so that both make the same poses.

    Through fewer than ``lost_after`` frames in a row without the person a tracking session coasts
    (the estimator steps with no valid points); the ``lost_after``-th miss loses the person (the
    session goes ``lost`` and resets its pipeline, so the next person starts from a fresh history),
    and frames give no pose until the person is found again.
    """

    def __init__(self, lost_after: int) -> None:
        self.lost_after = lost_after
        self.misses = 0

    def update(self, found: bool, *, tracking: bool) -> bool:
        """Count one frame; True when a session that is ``tracking`` must now go lost."""
        if found:
            self.misses = 0
            return False
        self.misses += 1
        return tracking and self.misses >= self.lost_after

    def clear(self) -> None:
        self.misses = 0


@dataclass(frozen=True)
class PipelineOutput:
    w_points: np.ndarray | None  # (N, 3) world; None before calibration
    foreground: np.ndarray | None  # (N,) bool
    pose: Any  # model.runtime.PoseFrame | None
    found: bool
    reason: str
    latency_ms: dict[str, float]


class Pipeline:
    """Calibration apply + estimator + IK for one sensor."""

    def __init__(self, estimator: Any, ik: Any = None, segmenter_factory: Any = None, smoother: Any = None) -> None:
        self.estimator = estimator
        # An estimator whose step takes the frame's timestamp picks its history by time (issue 16)
        self._timed = "timestamp" in inspect.signature(estimator.step).parameters
        self.ik = ik
        self.smoother = smoother
        if segmenter_factory is None:
            from calibration.segment import Segmenter

            segmenter_factory = Segmenter
        self._segmenter_factory = segmenter_factory
        self._current: tuple[Any, Any] = (None, None)  # (calibration, segmenter), swapped as one
        self._reset_pending = True
        self._seen = False  # a person was found since the last reset: coasting is meaningful

    @property
    def calibration(self) -> Any:
        return self._current[0]

    def set_calibration(self, calibration: Any) -> None:
        segmenter = None if calibration is None else self._segmenter_factory(calibration)
        self._current = (calibration, segmenter)
        self.reset()

    def reset(self) -> None:
        """Forget the pose history (a new person, a new calibration); applied before the next step."""
        self._seen = False
        self._reset_pending = True

    def process(self, s_points: np.ndarray, *, estimate: bool = True, coast: bool = False,
                timestamp: float | None = None) -> PipelineOutput:
        """One frame (N, 3) sensor points -> world points, person mask and (if ``estimate``) pose.

        ``coast``: when the person is not found in this frame but was tracked until now, step the
        estimator anyway with no valid points (it keeps a presence flag per history frame), so a
        one- or two-frame segmentation dropout keeps the stream and the history's timing intact.
        """
        _, segmenter = self._current
        if segmenter is None:
            return PipelineOutput(None, None, None, False, "not calibrated", {})
        t0 = time.perf_counter()
        seg = segmenter.apply(s_points)
        t1 = time.perf_counter()
        latency = {"segment": (t1 - t0) * 1e3}
        w_points = np.asarray(seg.world_points, dtype=np.float32)
        foreground = np.asarray(seg.foreground, dtype=bool)
        pose = self.estimate(seg, latency, coast=coast, timestamp=timestamp) if estimate else None
        return PipelineOutput(w_points, foreground, pose, bool(seg.found), str(seg.reason), latency)

    def estimate(self, seg: Any, latency: dict[str, float] | None = None, *, coast: bool = False,
                 timestamp: float | None = None) -> Any:
        """The pose of one segmented frame (model, smoothing, IK), or None without a person.

        The part of ``process`` after segmentation; ``movin evaluate`` calls it directly to
        segment each clip once for all its rows. Stage times go into ``latency`` if given.
        """
        latency = {} if latency is None else latency
        found = bool(seg.found)
        if not (found or (coast and self._seen)):
            return None
        t1 = time.perf_counter()
        if self._reset_pending:
            self._reset_pending = False
            self.estimator.reset()
            if self.smoother is not None:
                self.smoother.reset()
        if self._timed and timestamp is not None:  # the sensor's time (s): history at fixed times back
            pose = self.estimator.step(seg.sampled, seg.valid, timestamp=timestamp)
        else:
            pose = self.estimator.step(seg.sampled, seg.valid)
        self._seen = self._seen or found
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


def make_smoother(estimator: Any) -> Any:
    """A One Euro pose filter for this estimator's skeleton (None if it has none, as test doubles)."""
    from model.smoothing import PoseSmoother

    skeleton = getattr(estimator, "skeleton", None)
    return None if skeleton is None else PoseSmoother(skeleton)


def load_estimator(checkpoint: str | None) -> tuple[Any, Any]:
    """The real estimator and its foot-contact IK, rebuilt from the checkpoint alone."""
    from model.ik import FootContactIK
    from model.runtime import PoseEstimator

    estimator = PoseEstimator.from_checkpoint(checkpoint)
    return estimator, FootContactIK(estimator.skeleton)


GROUND_PARAMS = ("distance_threshold", "ransac_n", "num_iterations")
BACKGROUND_KINDS = ("beam", "voxel")


class Calibrator:
    """Fits, validates and persists the calibration of each sensor under ``directory``."""

    def __init__(self, directory: str | Path, n_points: int = 256) -> None:
        self.directory = Path(directory)
        self.n_points = n_points  # what the model takes per frame (set from the estimator at start-up)

    def path(self, sensor: str) -> Path:
        return self.directory / f"{sensor}.json"

    def load(self, sensor: str) -> Any:
        """The stored calibration of ``sensor``, or None (missing or unreadable: logged)."""
        from calibration.errors import CalibrationError
        from calibration.store import Calibration

        path = self.path(sensor)
        if not path.exists():
            return None
        try:
            return Calibration.load(path)
        except CalibrationError as e:
            log.warning("calibration of %s at %s not loaded: %s", sensor, path, e)
            return None

    def save(self, sensor: str, calibration: Any) -> Any:
        self.directory.mkdir(parents=True, exist_ok=True)
        calibration.save(self.path(sensor))
        return calibration

    def delete(self, sensor: str) -> bool:
        path = self.path(sensor)
        existed = path.exists()
        for p in (path, path.with_name(path.stem + ".background.npz")):
            p.unlink(missing_ok=True)
        return existed

    def from_document(self, sensor: str, document: dict) -> Any:
        """Validate a calibration document (raises CalibrationError naming the problem).

        Beyond ``Calibration.from_dict``, the segmenter is built and run once on a one-point frame,
        so parameters that load but cannot run (wrong types, absurd sizes) are refused here, with a
        422, rather than failing on every live frame.
        """
        import dataclasses

        from calibration.errors import CalibrationError
        from calibration.segment import Segmenter
        from calibration.store import Calibration

        try:
            calibration = dataclasses.replace(Calibration.from_dict(document), sensor_id=sensor)
        except CalibrationError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as e:
            raise CalibrationError(f"calibration document is malformed: {type(e).__name__}: {e}") from None
        try:
            segmenter = Segmenter(calibration)
        except Exception as e:  # noqa: BLE001 - whatever breaks, the document is what is wrong
            raise CalibrationError(f"calibration does not run: {type(e).__name__}: {e}") from None
        if segmenter.config.n_points != self.n_points:
            raise CalibrationError(f"calibration parameters.segment.n_points is {segmenter.config.n_points!r}; "
                                   f"the model takes {self.n_points} points a frame")
        try:
            segmenter.apply(np.zeros((1, 3), np.float32))
        except Exception as e:  # noqa: BLE001 - whatever breaks, the document is what is wrong
            raise CalibrationError(f"calibration does not run: {type(e).__name__}: {e}") from None
        return calibration

    def fit(self, sensor: str, frames: list[np.ndarray], *, base: Any = None, ground: bool = True,
            background: bool = False, kind: str = "beam", **params: Any) -> Any:
        """A new calibration from ``frames`` (each (N, 3) sensor points), saved; ``base`` keeps what
        is not refitted (the ground when only the background is captured, and vice versa)."""
        from calibration.background import BeamBackground, VoxelBackground
        from calibration.errors import CalibrationError
        from calibration.ground import estimate_ground
        from calibration.store import Calibration

        unknown = set(params) - set(GROUND_PARAMS)
        if unknown:
            raise CalibrationError(f"unknown calibration parameters {sorted(unknown)}")
        calibration = base if base is not None else Calibration(sensor_id=sensor)
        if ground:
            estimate = estimate_ground(frames, **params)
            calibration = calibration.with_ground(estimate, **params)
        elif not calibration.has_ground:
            raise CalibrationError(f"sensor {sensor!r} has no ground calibration to add a background to")
        if background:
            if kind not in BACKGROUND_KINDS:
                raise CalibrationError(f"background kind {kind!r} is not one of {BACKGROUND_KINDS}")
            model = BeamBackground(calibration.sensor) if kind == "beam" else VoxelBackground()
            calibration = calibration.with_background(model.fit(frames))
        return self.save(sensor, calibration)
