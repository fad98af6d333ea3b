"""The typed seams of the tracker: what it asks of an estimator, a pose filter and a segmenter.

The shipped model (``model.runtime.PoseEstimator``), the non-learned baseline
(``model.baseline.PointFitBaseline``) and the tests' doubles are all ``Estimator``s; the One Euro
smoother (``model.smoothing.PoseSmoother``) and the foot-contact IK (``model.ik.FootContactIK``)
are ``PoseFilter``s; ``calibration.segment.Segmenter`` is a ``Segmenter``. They match by shape
(``typing.Protocol``), so none of them imports this module.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from model.pose import PoseFrame
from model.skeleton import Skeleton

if TYPE_CHECKING:
    from calibration.segment import Segmentation
    from calibration.store import Calibration


@runtime_checkable
class Estimator(Protocol):
    """A causal pose estimator of one person: ``step`` once per frame, ``reset`` between people."""

    skeleton: Skeleton

    def reset(self) -> None: ...

    def step(self, sampled: np.ndarray, valid: np.ndarray) -> PoseFrame:
        """sampled (N, 3) world points of the person, valid (N,) bool -> this frame's pose. An
        estimator whose ``step`` also takes ``timestamp=`` (seconds, the sensor's clock; the shipped
        model keeps its point history by time) gets each frame's."""
        ...


@runtime_checkable
class PoseFilter(Protocol):
    """A causal per-frame pose transform (smoothing, IK); ``reset`` forgets the past frames."""

    def reset(self) -> None: ...

    def apply(self, frame: PoseFrame) -> PoseFrame: ...


class Segmenter(Protocol):
    """Sensor points (N, 3) -> the person, in the calibrated world."""

    def apply(self, s_points: np.ndarray) -> Segmentation: ...


class SegmenterFactory(Protocol):
    def __call__(self, calibration: Calibration) -> Segmenter: ...
