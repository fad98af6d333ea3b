"""The live tracker: the per-frame data path of one sensor (segmentation, estimator, smoothing, IK
and the rule for losing and finding the person), with no server in it.

Every command runs the same ``LiveTracker``: the server's sessions (``server.session``), ``movin
infer`` (``evaluation.infer``), ``movin evaluate`` and ``movin bench`` (``evaluation``).
"""

from tracker.live import (
    LOST_AFTER,
    FrameResult,
    LiveTracker,
    build_tracker,
    load_estimator,
    make_body_scale,
    make_smoother,
)
from tracker.seams import Estimator, PoseFilter, Segmenter, SegmenterFactory

__all__ = ["LOST_AFTER", "Estimator", "FrameResult", "LiveTracker", "PoseFilter", "Segmenter",
           "SegmenterFactory", "build_tracker", "load_estimator", "make_body_scale", "make_smoother"]
