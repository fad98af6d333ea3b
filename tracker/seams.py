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
    from calibration.segment import PeopleSegmentation, Prior
    from calibration.store import Calibration


@runtime_checkable
class Estimator(Protocol):
    """A causal pose estimator of one person: ``step`` once per frame, ``reset`` between people.
    The tracker makes one per person: ``fork()`` where the estimator has it (a copy with its own
    state sharing the network), else a deep copy."""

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
    """Sensor points (N, 3) and the priors of the people followed -> every candidate person, in
    the calibrated world; a pure step (``calibration.segment.Segmenter.segment``)."""

    def segment(self, s_points: np.ndarray, priors: tuple[Prior, ...] = ()) -> PeopleSegmentation: ...


class SegmenterFactory(Protocol):
    def __call__(self, calibration: Calibration) -> Segmenter: ...
