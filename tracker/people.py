"""Who is who: the people tracker's identities, association and the rule for losing and finding.

``PeopleRule.update(people) -> Association`` takes one frame's candidate people (the segmenter's
``PeopleSegmentation``) and decides, for every person it follows, whether this frame found them
and which candidate is theirs:

- **prediction**: each person's centroid (world x, z) moves on at their smoothed velocity; a
  person not found for m frames is looked for at m + 1 frames of that motion, within
  ``calibration.segment.follow_gate`` (``SegmentConfig.max_jump``, growing by a quarter a frame
  unseen: the segmenter's gate too);
- **association**: one candidate per person and one person per candidate, at the least total
  cost (``scipy.optimize.linear_sum_assignment``), the cost of a pair the distance from the
  prediction plus ``SIZE_WEIGHT`` times the difference of heights (a child beside an adult);
  a candidate the segmenter split from a cluster by this person's prior is theirs at half cost;
- **coasting and loss**: a person not found coasts (their pose pipeline steps with no points)
  through ``lost_after - 1`` misses; the ``lost_after``-th still coasts, then they leave
  (``("leave", id)``) and their pipeline is free for someone else. A miss while hidden behind
  someone found in the same frame (the prediction in their shadow from the sensor: farther, and
  within ``HIDE_WIDTH`` of the line of sight through them) does not count towards ``lost_after``:
  the person coasts through being passed in front of, up to ``max_hidden`` frames in a row;
- **new people**: a candidate no one claims is a new person, with the next id (``("enter", id)``),
  while fewer than ``max_people`` are followed; beyond that it is counted (``extra``), not followed.

The priors it hands the segmenter for the next frame (``priors()``) are the predictions of the
people it follows, so segmentation stays a pure step. The rule depends on segmentation only, not
on poses; ``tracker.live.LiveTracker`` runs a pose pipeline per person on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy.optimize import linear_sum_assignment

from calibration.segment import PeopleSegmentation, PersonCluster, Prior, follow_gate

SIZE_WEIGHT = 0.5  # m of cost per m of height difference
HIDE_WIDTH = 0.7  # m: a person found this near the line of sight to someone farther hides them
MAX_HIDDEN = 40  # frames (2 s at 20 Hz) a person hidden behind another coasts at most
VELOCITY_ALPHA = 0.5  # weight of the newest frame's motion in the smoothed velocity
MAX_SPEED = 0.3  # m a frame (6 m/s at 20 Hz): a faster apparent motion is a segmentation jump, not walking


class PersonState(str, Enum):
    TRACKING = "tracking"  # found in this frame
    COASTING = "coasting"  # not found, not lost yet: the pose goes on from the history


@dataclass
class Person:
    """One person followed: their id and where the segmentation last saw them."""

    id: int
    centroid: np.ndarray  # (2,) world x, z when last found
    top: float  # m, their highest return when last found
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) m a frame
    misses: int = 0  # frames in a row not found
    exposed_misses: int = 0  # of those, the frames they were not hidden behind someone found
    frames: int = 0  # frames found
    s_wedge: np.ndarray | None = None
    wedge_budget: int = 0

    @property
    def state(self) -> PersonState:
        return PersonState.TRACKING if self.misses == 0 else PersonState.COASTING

    def predicted(self) -> np.ndarray:
        """(2,) where they should be this frame."""
        return self.centroid + self.velocity * (self.misses + 1)

    def prior(self) -> Prior:
        return Prior(self.predicted(), self.top, self.misses, self.s_wedge, self.wedge_budget)

    def found(self, cluster: PersonCluster) -> None:
        xz = np.asarray(cluster.centroid, dtype=np.float64)[[0, 2]]
        if self.frames:
            step = (xz - self.centroid) / (self.misses + 1)
            if np.linalg.norm(step) <= MAX_SPEED:
                self.velocity = (1 - VELOCITY_ALPHA) * self.velocity + VELOCITY_ALPHA * step
            else:
                self.velocity = np.zeros(2)
        self.centroid, self.top = xz, cluster.top
        self.s_wedge, self.wedge_budget = cluster.s_wedge, cluster.wedge_budget
        self.misses = self.exposed_misses = 0
        self.frames += 1


@dataclass(frozen=True)
class Association:
    """One frame's decision: ``matches`` (person, candidate index or -1 when coasting) of everyone
    followed in this frame (those who leave on it included, coasting), ``entered`` / ``left`` the
    ids that came and went on it, ``extra`` the candidates beyond ``max_people``."""

    matches: tuple[tuple[Person, int], ...]
    entered: tuple[int, ...] = ()
    left: tuple[int, ...] = ()
    extra: int = 0

    @property
    def events(self) -> tuple[tuple[str, int], ...]:
        return tuple(("enter", i) for i in self.entered) + tuple(("leave", i) for i in self.left)


class PeopleRule:
    """The identities of one sensor's people (see the module docstring)."""

    def __init__(self, *, lost_after: int, max_people: int = 1, max_jump: float = 0.8,
                 max_hidden: int = MAX_HIDDEN) -> None:
        if isinstance(lost_after, bool) or not isinstance(lost_after, int) or lost_after < 1:
            raise ValueError(f"lost_after must be an integer >= 1, got {lost_after!r}")
        if isinstance(max_people, bool) or not isinstance(max_people, int) or not 1 <= max_people <= 64:
            raise ValueError(f"max_people must be an integer in 1..64, got {max_people!r}")
        self.lost_after = lost_after
        self.max_people = max_people
        self.max_jump = float(max_jump)
        self.max_hidden = int(max_hidden)
        self.sensor_xz = np.zeros(2)  # the sensor's world x, z (the apex of the shadows)
        self.reset()

    def reset(self) -> None:
        """Forget everyone; ids start again from 1."""
        self.people: list[Person] = []
        self._next_id = 1

    def priors(self) -> tuple[Prior, ...]:
        """The segmenter's priors for the next frame, in the order of ``people``."""
        return tuple(p.prior() for p in self.people)

    def update(self, seg: PeopleSegmentation) -> Association:
        """Associate one frame's candidates (segmented with ``priors()``) with the people followed."""
        clusters = seg.people
        taken: dict[int, int] = {}  # person index -> candidate index
        if self.people and clusters:
            cost = np.full((len(self.people), len(clusters)), np.inf)
            for i, person in enumerate(self.people):
                pred, gate = person.predicted(), follow_gate(self.max_jump, person.misses)
                for j, cluster in enumerate(clusters):
                    d = float(np.linalg.norm(np.asarray(cluster.centroid)[[0, 2]] - pred))
                    if d > gate:
                        continue
                    c = d + SIZE_WEIGHT * abs(cluster.top - person.top)
                    cost[i, j] = 0.5 * c if cluster.prior == i else c
            finite = np.isfinite(cost)
            if finite.any():
                rows, cols = linear_sum_assignment(np.where(finite, cost, 1e6))
                taken = {int(i): int(j) for i, j in zip(rows, cols) if finite[i, j]}
        matches, left, kept = [], [], []
        front = [np.asarray(clusters[j].centroid, dtype=np.float64)[[0, 2]] for j in taken.values()]
        for i, person in enumerate(self.people):
            if i in taken:
                person.found(clusters[taken[i]])
                matches.append((person, taken[i]))
                kept.append(person)
                continue
            person.misses += 1
            if not self._hidden(person.predicted(), front):
                person.exposed_misses += 1
            matches.append((person, -1))  # the lost_after-th miss still coasts
            if person.exposed_misses >= self.lost_after or person.misses >= max(self.max_hidden, self.lost_after):
                left.append(person.id)
            else:
                kept.append(person)
        claimed = set(taken.values())
        entered, extra = [], 0
        for j, cluster in enumerate(clusters):
            if j in claimed:
                continue
            if len(kept) >= self.max_people:
                extra += 1
                continue
            person = Person(self._next_id, np.zeros(2), 0.0)
            self._next_id += 1
            person.found(cluster)
            kept.append(person)
            matches.append((person, j))
            entered.append(person.id)
        self.people = kept
        return Association(tuple(matches), tuple(entered), tuple(left), extra)

    def _hidden(self, at: np.ndarray, front: list[np.ndarray]) -> bool:
        """Is world (x, z) ``at`` in the shadow of one of the people found at ``front``?"""
        sight = at - self.sensor_xz
        reach = float(np.linalg.norm(sight))
        if reach < 1e-6:
            return False
        u = sight / reach
        for q in front:
            rel = q - self.sensor_xz
            along = float(rel @ u)
            if 0.0 < along < reach and abs(float(rel[0] * u[1] - rel[1] * u[0])) <= HIDE_WIDTH:
                return True
        return False
