"""Several people before one sensor: the segmenter's candidates, the people rule, the tracker.

A synthetic room (``calibration.synthetic``) with people walking on known paths; the real
segmenter and the real rule; the fake estimator (its root is the centroid of the points it gets).
"""

from __future__ import annotations

import numpy as np
import pytest
from server_doubles import FakeEstimator

from calibration import synthetic as sy
from calibration.background import BeamBackground
from calibration.ground import estimate_ground
from calibration.segment import Segmenter
from calibration.store import Calibration
from model.sensor import SensorSpec
from tracker import LiveTracker, PeopleRule

SPEC = SensorSpec()
ROOM = sy.Room(half_width=5.0, depth=8.0)
T = sy.sensor_transform(1.25, np.deg2rad(-7.0), np.deg2rad(1.5))


@pytest.fixture(scope="module")
def calibration():
    rng = np.random.default_rng(0)
    empty = [sy.render(SPEC, T, ROOM, rng=rng)[0] for _ in range(8)]
    return Calibration(sensor=SPEC).with_ground(estimate_ground(empty)).with_background(BeamBackground(SPEC).fit(empty))


def frames_of(paths, n, seed=1):
    """n frames of people at ``paths[i](k) -> (x, z)`` (None: not in the room), and their places."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        places = [p(k) for p in paths]
        bodies = [sy.person(x, z, phase=0.4 * k + i) for i, (x, z) in enumerate(pl for pl in places if pl)]
        out.append((sy.render(SPEC, T, ROOM, bodies, rng=rng)[0], places))
    return out


def ids_near(result, places, tol=0.35):
    """{path index: id of the tracked person whose centroid is within tol of it}."""
    got = {}
    for p in result.people:
        if p.centroid is None:
            continue
        for i, place in enumerate(places):
            if place is not None and np.hypot(p.centroid[0] - place[0], p.centroid[2] - place[1]) < tol:
                got[i] = p.person
    return got


def test_every_person_sized_cluster_is_a_candidate(calibration):
    (points, _), = frames_of([lambda k: (-1.3, 3.5), lambda k: (0.0, 3.0), lambda k: (1.3, 4.0)], 1)
    people = Segmenter(calibration).segment(points)
    xs = sorted(round(float(p.centroid[0]), 1) for p in people.people)
    assert len(xs) == 3 and xs == pytest.approx([-1.3, 0.0, 1.3], abs=0.15)
    assert all(p.prior == -1 for p in people.people)


def test_segmentation_is_a_pure_step(calibration):
    frames = frames_of([lambda k: (0.3 * k - 1.0, 3.0)], 4)
    segmenter = Segmenter(calibration)
    first = [segmenter.segment(f) for f, _ in frames]
    again = [segmenter.segment(f) for f, _ in reversed(frames)][::-1]
    for a, b in zip(first, again):
        assert [len(p.rows) for p in a.people] == [len(p.rows) for p in b.people]
        for p, q in zip(a.people, b.people):
            np.testing.assert_array_equal(p.rows, q.rows)


def test_two_people_crossing_keep_their_ids_through_the_one_hidden_behind(calibration):
    """A walks left to right at 2 m; B slowly right to left at 4.5 m, behind A in the middle frames: B
    coasts while hidden (longer than lost_after: hidden misses do not count), is found again as B,
    and no id is ever given to anyone else."""
    n = 50

    def a(k):
        return -1.2 + 2.4 * k / (n - 1), 2.0

    def b(k):
        return 0.5 - 1.0 * k / (n - 1), 4.5

    tracker = LiveTracker(FakeEstimator(), calibration=calibration, max_people=2)  # lost_after 3
    owners: dict[int, set[int]] = {0: set(), 1: set()}
    coasted = run = 0
    for k, (points, places) in enumerate(frames_of([a, b], n)):
        result = tracker.step(points, k / 20)
        for i, pid in ids_near(result, places).items():
            owners[i].add(pid)
        coasting = [p.person for p in result.people if p.state == "coasting"]
        run = run + 1 if coasting else 0
        coasted = max(coasted, run)
        assert {p.person for p in result.people} <= {1, 2}, k
    assert owners[0] and owners[1] and len(owners[0]) == 1 and len(owners[1]) == 1 and owners[0] != owners[1]
    assert coasted > tracker.lost_after  # B was hidden longer than the rule would coast someone in view
    assert set(tracker.people) == {1, 2}


def test_two_people_who_meet_and_touch_stay_two(calibration):
    """Walking up to each other until their arms touch: the cluster they make is split by the
    previous frame's people, each keeping their id; a fresh segmenter splits them by their heads."""
    n = 14

    def a(k):
        return -1.2 + 0.95 * min(k, 10) / 10, 3.2  # ends at -0.25

    def b(k):
        return 1.2 - 0.95 * min(k, 10) / 10, 3.2  # ends at +0.25

    tracker = LiveTracker(FakeEstimator(), calibration=calibration, max_people=2)
    frames = frames_of([a, b], n)
    first = None
    for k, (points, places) in enumerate(frames):
        result = tracker.step(points, k / 20)
        assert len(result.people) == 2 and all(p.state == "tracking" for p in result.people), k
        got = ids_near(result, places, tol=0.2)
        first = first or got
        assert len(got) == 2 and got == first, k
    touching, _ = frames[-1]
    merged = Segmenter(calibration).segment(touching)
    assert len(merged.people) == 2
    assert sorted(float(p.centroid[0]) for p in merged.people) == pytest.approx([-0.25, 0.25], abs=0.12)


def test_one_person_with_raised_arms_is_not_split(calibration):
    rng = np.random.default_rng(3)
    for arms in (0.0, 1.0, 1.6):
        points, _ = sy.render(SPEC, T, ROOM, [sy.person(0.2, 3.0, arms_out=arms)], rng=rng)
        assert len(Segmenter(calibration).segment(points).people) == 1, arms


def test_enter_and_leave_events_and_a_new_id_for_a_new_person(calibration):
    def inside(k):
        return (0.0, 3.0) if 2 <= k < 8 or k >= 14 else None

    tracker = LiveTracker(FakeEstimator(), calibration=calibration, max_people=2, lost_after=3)
    events = {}
    for k, (points, _) in enumerate(frames_of([inside], 18)):
        result = tracker.step(points, k / 20)
        if result.events:
            events[k] = result.events
    # found at 2; missed at 8, 9, 10: the third miss coasts and leaves; a new person at 14
    assert events == {2: (("enter", 1),), 10: (("leave", 1),), 14: (("enter", 2),)}


def test_the_people_limit_counts_the_rest(calibration):
    paths = [lambda k: (-1.3, 3.5), lambda k: (0.0, 3.0), lambda k: (1.3, 4.0)]
    tracker = LiveTracker(FakeEstimator(), calibration=calibration, max_people=2)
    for k, (points, _) in enumerate(frames_of(paths, 3)):
        result = tracker.step(points, k / 20)
        assert len(result.people) == 2 and result.extra_people == 1
    assert tracker.people == (1, 2)
    # the two followed are the largest clusters: the nearer people, not the one at 4 m
    assert all(p.centroid[2] < 3.8 for p in result.people)
    with pytest.raises(ValueError, match="max_people"):
        LiveTracker(FakeEstimator(), max_people=0)


def test_each_person_has_their_own_pipeline(calibration):
    """Two people: two estimators (the first the one given, the second a fork), each fed only
    their own points; the labels name each return's person."""
    est = FakeEstimator()
    tracker = LiveTracker(est, calibration=calibration, max_people=2)
    frames = frames_of([lambda k: (-1.0, 3.0), lambda k: (1.0, 3.5)], 3)
    for k, (points, _) in enumerate(frames):
        result = tracker.step(points, k / 20)
    assert est.steps == 3  # the first person's pipeline is the estimator given
    roots = {p.person: p.pose.root_position for p in result.people}
    assert roots[1][0] == pytest.approx(-1.0, abs=0.15) and roots[2][0] == pytest.approx(1.0, abs=0.15)
    assert result.pose is result.people[0].pose  # the first person's pose, for one-person outputs
    assert set(np.unique(result.labels)) == {0, 1, 2} and (result.foreground == (result.labels > 0)).all()


def test_after_a_reset_a_person_gets_a_fresh_trackers_poses(calibration):
    """A replay that loops: the person walks, leaves the view, the file starts over (time goes
    back). The second pass's poses are those of a fresh tracker, exactly: nothing of the first
    pass survives (the sampling, the following, the history), whether the tracker lost the person
    or was reset."""
    from model.baseline import PointFitBaseline
    from tracker import build_tracker

    walk = [f for f, _ in frames_of([lambda k: (-1.0 + 0.08 * k, 3.0 + 0.05 * k)], 24, seed=4)]
    empty = [sy.render(SPEC, T, ROOM, rng=np.random.default_rng(9))[0]] * 4
    stamps = [k / 20 for k in range(len(walk))]

    def fresh():
        return build_tracker(PointFitBaseline(), body_scale=False, calibration=calibration)

    expected = [r.pose for r in fresh().run(walk, stamps)]
    looping = fresh()
    list(looping.run(walk + empty, stamps + [1.2 + k / 20 for k in range(len(empty))]))
    second = [r.pose for r in looping.run(walk, stamps)]
    reset = fresh()
    list(reset.run(walk[:10], stamps[:10]))
    reset.reset()
    after_reset = [r.pose for r in reset.run(walk, stamps)]
    for got in (second, after_reset):
        for p, q in zip(got, expected, strict=True):
            np.testing.assert_array_equal(p.positions, q.positions)
            np.testing.assert_array_equal(p.rotations, q.rotations)


def test_the_rule_on_its_own():
    """The rule without a segmenter: association by predicted position, then by size."""
    from calibration.segment import PeopleSegmentation, PersonCluster

    def cluster(x, z, top=1.75):
        c = np.array([x, 1.0, z])
        return PersonCluster(np.zeros(0, np.int64), np.zeros((0, 3)), c, c - 0.2, np.array([x, top, z]))

    def frame(*clusters):
        return PeopleSegmentation(np.zeros((0, 3)), tuple(clusters), 0, "ok")

    rule = PeopleRule(lost_after=2, max_people=3)
    first = rule.update(frame(cluster(0.0, 3.0), cluster(1.0, 3.0, top=1.2)))
    assert first.entered == (1, 2)
    for k in range(1, 4):  # they walk towards each other; person 1 moves +0.1 a frame, 2 -0.1
        assoc = rule.update(frame(cluster(1.0 - 0.1 * k, 3.0, top=1.2), cluster(0.1 * k, 3.0)))
        assert {p.id: j for p, j in assoc.matches} == {1: 1, 2: 0}
    # both at the same place: the heights tell them apart
    assoc = rule.update(frame(cluster(0.5, 3.0, top=1.2), cluster(0.5, 3.0)))
    assert {p.id: j for p, j in assoc.matches} == {1: 1, 2: 0}
    assert rule.update(frame()).left == () and rule.update(frame()).left == (1, 2)


def test_a_session_reports_each_person_and_the_state_the_tracker_decided(calibration):
    """The server's session: the phase is its own, tracking / lost the tracker's; describe (the
    REST sensor) lists the people of the last frame."""
    import threading

    from server.hub import Hub
    from server.metrics import Metrics
    from server.session import Phase, Session

    class Collect:
        def __init__(self):
            self.results, self.event = [], threading.Event()

        def offer(self, result):
            self.results.append(result)

    hub, out = Hub(), Collect()
    hub.subscribe("x", out)
    tracker = LiveTracker(FakeEstimator(), max_people=4, lost_after=2)
    session = Session("x", hub=hub, metrics=Metrics(), tracker=tracker, calibrator=None, calibration=calibration)
    frames = frames_of([lambda k: (-1.0, 3.0), lambda k: (1.0, 3.5)], 2)
    empty = sy.render(SPEC, T, ROOM, rng=np.random.default_rng(2))[0]
    try:
        for k, (points, _) in enumerate(frames):
            session._process(_ingest(k, points))
        info = session.describe()
        assert session.machine.state == Phase.ACTIVE and info["state"] == "tracking"
        assert [p["person"] for p in info["people"]] == [1, 2]
        assert info["people"][0]["position"][0] == pytest.approx(-1.0, abs=0.2)
        assert [len(r.people) for r in out.results] == [2, 2] and out.results[0].events == (("enter", 1),
                                                                                            ("enter", 2))
        for k in range(2):
            session._process(_ingest(2 + k, empty))
        assert session.describe()["state"] == "lost" and out.results[-1].events == (("leave", 1), ("leave", 2))
        # the frame they leave on still coasts them
        assert [(p["person"], p["state"]) for p in session.describe()["people"]] == [(1, "coasting"), (2, "coasting")]
    finally:
        session.stop()


def _ingest(seq, points):
    import time

    from server.session import IngestFrame

    return IngestFrame(seq, seq / 20, points, time.perf_counter())
