"""The live tracker: the per-frame data path of one sensor (segmentation, estimator, smoothing, IK
and the people rule: who is who, losing and finding them), with no server in it.

Every command runs the same ``LiveTracker``: the server's sessions (``server.session``), ``movin
infer`` (``evaluation.infer``), ``movin evaluate`` and ``movin bench`` (``evaluation``).
"""

from tracker.live import (
    LOST_AFTER,
    MAX_PEOPLE,
    FrameResult,
    LiveTracker,
    PersonResult,
    build_tracker,
    load_estimator,
    make_body_scale,
    make_smoother,
)
from tracker.people import PeopleRule, PersonState
from tracker.seams import Estimator, PoseFilter, Segmenter, SegmenterFactory

__all__ = ["LOST_AFTER", "MAX_PEOPLE", "Estimator", "FrameResult", "LiveTracker", "PeopleRule", "PersonResult",
           "PersonState", "PoseFilter", "Segmenter", "SegmenterFactory", "build_tracker", "load_estimator",
           "make_body_scale", "make_smoother"]
