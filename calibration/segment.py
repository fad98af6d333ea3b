"""Per-frame person segmentation: the calibration applied to one sensor frame.

For each frame (N returns in the sensor frame):

1. rows with NaN/inf coordinates, or the (0, 0, 0) of a missing return, are dropped and counted;
2. the background model keeps the returns nearer than the empty room (sensor frame, per beam);
3. those are moved to the calibrated world (y up, floor y = 0) and points within
   ``floor_clearance`` of the floor are dropped (when the calibration has a ground estimate);
4. Open3D's DBSCAN clusters what is left (a few hundred points, so it is cheap);
5. the person is the plausible cluster (enough points, tall enough, not too wide, not above
   ``max_top``) nearest to where the person was in the previous frame, or the largest one when the
   person was not seen recently; nearby plausible fragments (an arm cut off by self-occlusion) are
   merged into it;
6. statistical outliers (Open3D ``remove_statistical_outlier``) are removed;
7. the paper's fixed input: 256 points, a seeded random subset above 256, zero padding below, with
   a validity mask, world coordinates.

A frame of more than ``max_returns`` returns (a depth camera, a 64-128 ring LiDAR) is thinned
first (``calibration.thinning``): steps 1-6 run on every k-th return plus, while a person is
followed, the returns in the wedge of directions that held them last frame (at most
``roi_returns``, enough for about ``person_returns`` of the person's; the stride then thins to
``follow_returns``); on a frame that looks for a person, the stride's candidates seed the returns
between them and their stride neighbours (at most ``roi_returns``), and a person found with fewer
than ``n_points`` returns grows by its own wedge's candidates inside its box grown by
``roi_pad``. ``examined`` lists the returns looked at and ``world_points`` holds theirs only; the
others are neither person nor background. ``regrow_radius`` > 0 (a noisy depth camera) adds the
valid returns near the person above the floor.

Without a background model every finite return is a candidate (slower: clustering then runs on up
to ``max_cluster_points`` random returns and the rest take their nearest neighbour's label).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from calibration.errors import CalibrationError
from calibration.frames import squared_ranges
from calibration.thinning import in_wedge, stride, wedge_normals

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


# Two people's tops in one cluster (Segmenter._split_by_heads): slices of HEAD_BIN along its main
# axis, two peaks HEAD_APART apart and above HEAD_MIN, with the skyline HEAD_DIP lower between them.
HEAD_BIN = 0.05  # m
HEAD_APART = 0.3  # m
HEAD_MIN = 1.0  # m above the floor
HEAD_DIP = 0.15  # m
FEET_GAP = 0.4  # m above the floor: below this, between two people, there is no one's leg
CLAIM_PAD = 0.1  # m: a prior claims the clusters whose box, grown by this, holds its prediction

GATE_GROWTH = 0.25  # of max_jump, per frame a person was not seen (follow_gate)

# A frame this many times max_returns or larger is taken to come in ray order (see _in_wedge); a
# smaller one (a Mid-360's 20,000 returns, in firing order) has every return tested for the wedge.
ORDERED_ABOVE = 4


def _gaps(members: np.ndarray, k: int, n: int, budget: int) -> np.ndarray:
    """Frame indices between stride returns: for each stride return c in ``members`` (indices into
    the stride's returns, ascending), the k - 1 returns after it and the k - 1 before it, every
    k2-th of them so that at most ``budget`` remain, evenly spaced, all below ``n``."""
    inside = np.zeros(-(-n // k), dtype=bool)
    inside[members] = True
    inside[:-1] |= inside[1:]  # the gap after stride return c is taken when c or c + 1 is a member
    cells = np.flatnonzero(inside)  # (C,)
    # the gaps' returns cells[c] * k + 1 ... + k - 1, every k2-th of the C (k - 1) of them
    j = np.arange(0, len(cells) * (k - 1), stride(len(cells) * (k - 1), budget))
    fine = cells[j // (k - 1)] * k + 1 + j % (k - 1)
    return fine[fine < n]


def _box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) of ``points`` (M, 3): reduced along the rows of a (3, M) copy, a tenth
    of the cost of an axis-0 reduction of the (M, 3) array at a few hundred points."""
    columns = points.T.copy()
    return columns.min(axis=1), columns.max(axis=1)


@dataclass(frozen=True)
class SegmentConfig:
    n_points: int = 256
    floor_clearance: float = 0.03  # m above the floor that still counts as floor
    eps: float = 0.15  # DBSCAN neighbourhood, m (beam spacing is 5.5 cm at 5 m)
    min_points: int = 4  # DBSCAN core-point neighbours
    min_cluster_points: int = 15  # fewer returns than this is not a person
    min_height_extent: float = 0.35  # m of vertical extent (the FOV may cut the person)
    max_top: float = 2.6  # m: highest point of a person
    max_width: float = 2.4  # m: horizontal extent (arms spread)
    max_jump: float = 0.8  # m: centroid motion between frames still taken as the same person
    lost_after: int = 20  # frames without the person before continuity is forgotten
    merge_gap: float = 0.25  # m: fragments this near the person's bounding box join it
    nb_neighbors: int = 8  # remove_statistical_outlier; 0 disables outlier removal
    std_ratio: float = 5.0
    cluster_voxel: float = 0.05  # m: DBSCAN runs on one point per voxel (0: on every point)
    max_reps: int = 250  # voxels: above this the voxel grows (see Segmenter._cluster)
    max_cluster_points: int = 4000
    max_returns: int = 12000  # a larger frame is thinned (0: never); above the ML-X grid (10,752 rays)
    roi_returns: int = 3000  # at most this many more, around where the person is
    follow_returns: int = 6000  # while a person is followed, the stride takes at most this many (0: max_returns)
    person_returns: int = 512  # while following, the wedge's sample aims at this many of the person's (0: roi_returns)
    roi_pad: float = 0.2  # m: the person's box and wedge grow by this for those
    regrow_radius: float = 0.0  # m: returns this near the person join it (0: off; see Segmenter._regrow)
    seed: int = 0

    @classmethod
    def from_dict(cls, values: dict) -> SegmentConfig:
        if not isinstance(values, dict):
            raise CalibrationError(f"segment parameters {values!r} are not an object")
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise CalibrationError(f"unknown segment parameters {unknown}")
        for name, value in values.items():
            kind = type(getattr(cls, name))
            lo, hi = _SEGMENT_BOUNDS[name]
            ok_type = not isinstance(value, bool) and (
                isinstance(value, int) if kind is int else isinstance(value, (int, float))
            )
            if not ok_type or not np.isfinite(value):
                raise CalibrationError(
                    f"calibration parameter segment.{name} must be a finite {kind.__name__}, got {value!r}"
                )
            if not lo <= value <= hi:
                raise CalibrationError(f"calibration parameter segment.{name} must be in [{lo}, {hi}], got {value!r}")
        return cls(**{k: (float(v) if type(getattr(cls, k)) is float else int(v)) for k, v in values.items()})


# Accepted range of each SegmentConfig field (from_dict refuses anything else, naming the field).
_SEGMENT_BOUNDS: dict[str, tuple[float, float]] = {
    "n_points": (1, 65536), "floor_clearance": (0.0, 1.0), "eps": (1e-3, 2.0), "min_points": (1, 1000),
    "min_cluster_points": (1, 100000), "min_height_extent": (0.0, 3.0), "max_top": (0.1, 10.0),
    "max_width": (0.1, 10.0), "max_jump": (0.01, 10.0), "lost_after": (0, 100000), "merge_gap": (0.0, 5.0),
    "nb_neighbors": (0, 1000), "std_ratio": (0.1, 100.0), "cluster_voxel": (0.0, 1.0),
    "max_reps": (1, 1000000), "max_cluster_points": (1, 10000000), "seed": (0, 2**63 - 1),
    "max_returns": (0, 100000000), "roi_returns": (0, 100000000), "follow_returns": (0, 100000000),
    "person_returns": (0, 100000000), "roi_pad": (0.0, 2.0), "regrow_radius": (0.0, 1.0),
}


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields, not objects
class Segmentation:
    """One frame's result. ``world_points`` (N, 3) all input returns in the world (NaN rows stay
    NaN), ``foreground`` (N,) the person's returns, ``sampled`` (n_points, 3) world, ``valid``
    (n_points,), ``found`` whether a person was found and ``reason`` why not (or "ok").

    A thinned frame (more than ``max_returns`` returns) has ``examined`` (M,) int64, the frame
    indices of the M returns it looked at (the stride's, then the wedge's), and ``world_points``
    (M, 3) holds those only, row i return ``examined[i]`` (a world copy of every return would cost
    more than the segmentation; ``person_world()`` works either way). ``foreground`` stays (N,).
    """

    world_points: np.ndarray
    foreground: np.ndarray
    sampled: np.ndarray
    valid: np.ndarray
    found: bool
    reason: str
    n_invalid: int = 0  # dropped NaN/inf/zero rows
    n_candidates: int = 0  # returns left after background and floor removal
    centroid: np.ndarray | None = None  # (3,) world, of the person
    examined: np.ndarray | None = None  # (M,) int64 frame indices; None when the frame was not thinned

    def examined_mask(self) -> np.ndarray:
        """(N,) bool: the returns looked at (all of them when the frame was not thinned)."""
        if self.examined is None:
            return np.ones(len(self.foreground), dtype=bool)
        mask = np.zeros(len(self.foreground), dtype=bool)
        mask[self.examined] = True
        return mask

    def person_world(self) -> np.ndarray:
        """(P, 3) world points of the person's returns, in frame order."""
        if self.examined is None:
            return self.world_points[self.foreground]
        order = np.argsort(self.examined, kind="stable")
        rows = order[self.foreground[self.examined[order]]]
        return self.world_points[rows]


@dataclass(frozen=True, eq=False)  # holds arrays
class Prior:
    """What the tracker expects of one person it follows, for this frame: ``centroid`` (2,) the
    predicted world x, z, ``top`` their height (m, the highest return; 0: unknown), ``unseen``
    the frames since they were last found (the gate grows with it), ``s_wedge`` (K, 3) the
    sensor-frame normals of the wedge of directions that held them (a thinned frame's returns
    around them; None: none) and ``wedge_budget`` the returns that wedge may add."""

    centroid: np.ndarray
    top: float = 0.0
    unseen: int = 0
    s_wedge: np.ndarray | None = None
    wedge_budget: int = 0


@dataclass(frozen=True, eq=False)  # holds arrays
class PersonCluster:
    """One candidate person of a frame: ``rows`` (P,) rows of ``PeopleSegmentation.world_points``,
    ``g_points`` (P, 3) their world points, ``centroid`` (3,), ``lo`` / ``hi`` (3,) the box,
    ``prior`` the index of the prior that claimed (or split) it (-1: none), and for the next
    frame of a thinned sensor ``s_wedge`` (K, 3) / ``wedge_budget`` (see ``Prior``)."""

    rows: np.ndarray
    g_points: np.ndarray
    centroid: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    prior: int = -1
    s_wedge: np.ndarray | None = None
    wedge_budget: int = 0
    sampled: np.ndarray | None = None  # (n_points, 3) when the sample is given (a one-person Segmentation)
    valid: np.ndarray | None = None  # (n_points,)

    @property
    def top(self) -> float:
        return float(self.hi[1])


@dataclass(frozen=True, eq=False)  # holds arrays
class PeopleSegmentation:
    """One frame's candidate people (``Segmenter.segment``): ``world_points`` (M, 3) the returns
    examined in the world (M = N unless thinned, see ``Segmentation``), ``examined`` (M,) their
    frame indices or None, ``people`` every person-sized cluster, ``n_returns`` N, and why there
    are none (``reason``)."""

    world_points: np.ndarray
    people: tuple[PersonCluster, ...]
    n_returns: int
    reason: str
    n_invalid: int = 0
    n_candidates: int = 0
    examined: np.ndarray | None = None

    @property
    def found(self) -> bool:
        return bool(self.people)

    def foreground(self, which: list[int] | None = None) -> np.ndarray:
        """(N,) bool: the returns of the people ``which`` (indices into ``people``; None: all)."""
        mask = np.zeros(self.n_returns, dtype=bool)
        for k in range(len(self.people)) if which is None else which:
            rows = self.people[k].rows
            mask[rows if self.examined is None else self.examined[rows]] = True
        return mask

    @classmethod
    def of(cls, seg) -> PeopleSegmentation:
        """A one-person ``Segmentation`` (or anything with its ``sampled``, ``valid``, ``found``
        and ``reason``) as candidates, its sample kept: zero or one person."""
        people: tuple[PersonCluster, ...] = ()
        if seg.found:
            g = np.asarray(seg.sampled)[np.asarray(seg.valid, dtype=bool)]
            centroid = getattr(seg, "centroid", None)
            if centroid is None:
                centroid = g.mean(axis=0) if len(g) else np.zeros(3)
            lo, hi = (g.min(axis=0), g.max(axis=0)) if len(g) else (np.zeros(3), np.zeros(3))
            people = (PersonCluster(np.zeros(0, np.int64), g, np.asarray(centroid, dtype=np.float64), lo, hi,
                                    sampled=seg.sampled, valid=seg.valid),)
        foreground = getattr(seg, "foreground", None)
        return cls(getattr(seg, "world_points", np.zeros((0, 3), np.float32)), people,
                   0 if foreground is None else len(foreground), str(seg.reason), getattr(seg, "n_invalid", 0),
                   getattr(seg, "n_candidates", 0), getattr(seg, "examined", None))


def follow_gate(max_jump: float, unseen: int) -> float:
    """How far (m) from its predicted place a person not seen for ``unseen`` frames may be found:
    ``max_jump``, and a quarter of it more each frame unseen (their prediction already walks on)."""
    return max_jump * (1.0 + GATE_GROWTH * unseen)


def sample_points(g_points: np.ndarray, n_points: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The network's fixed input from one person's world points (P, 3): (sampled (n_points, 3),
    valid (n_points,)); a random subset (``rng``) above ``n_points``, zero padding below."""
    sampled = np.zeros((n_points, 3), dtype=np.float32)
    valid = np.zeros(n_points, dtype=bool)
    if len(g_points) > n_points:
        sampled[:] = g_points[rng.choice(len(g_points), n_points, replace=False)]
        valid[:] = True
    else:
        sampled[: len(g_points)] = g_points
        valid[: len(g_points)] = True
    return sampled, valid


class Segmenter:
    """Per-sensor segmentation. ``segment`` is a pure step (a frame and the tracker's priors in,
    every candidate person out); ``apply`` is the calibration tools' one-person view of it, which
    follows the person it returned last (the live tracker does not use it)."""

    def __init__(self, calibration, config: SegmentConfig | None = None):
        if config is None:
            config = SegmentConfig.from_dict(calibration.parameters.get("segment", {}))
        self.calibration = calibration
        self.config = config
        T = np.asarray(calibration.T_world_sensor, dtype=np.float64)
        self._R = T[:3, :3].T.astype(np.float32)  # (3, 3) so that world = sensor @ _R + _t
        self._t = T[:3, 3].astype(np.float32)
        # Without a ground estimate the world's y = 0 is not the floor: nothing to cut there.
        self._has_floor = getattr(calibration, "ground", None) is not None
        self.reset()

    def reset(self) -> None:
        """Forget whom ``apply`` follows, and restart its sampling."""
        self._rng = np.random.default_rng(self.config.seed)
        self._follow: Prior | None = None
        self._frames_since_seen = 0

    # --- the one-person view ----------------------------------------------------------------------

    def apply(self, s_points) -> Segmentation:
        """Segment one frame of returns ``s_points`` (N, 3) in the sensor frame: the person
        followed (the one found last within ``lost_after`` frames), else the largest."""
        c = self.config
        priors = ()
        if self._follow is not None and self._frames_since_seen < c.lost_after:
            priors = (dataclasses.replace(self._follow, unseen=self._frames_since_seen),)
        people = self.segment(s_points, priors)
        if not people.people:
            self._frames_since_seen += 1
            return Segmentation(people.world_points, np.zeros(people.n_returns, dtype=bool),
                                np.zeros((c.n_points, 3), dtype=np.float32), np.zeros(c.n_points, dtype=bool),
                                False, people.reason, people.n_invalid, people.n_candidates,
                                examined=people.examined)
        # the one followed, else the first: the one grown from the largest cluster
        k = next((i for i, p in enumerate(people.people) if p.prior == 0), 0)
        person = people.people[k]
        self._follow = Prior(person.centroid[[0, 2]], person.top, 0, person.s_wedge, person.wedge_budget)
        self._frames_since_seen = 0
        sampled, valid = sample_points(person.g_points, c.n_points, self._rng)
        return Segmentation(people.world_points, people.foreground([k]), sampled, valid, True, people.reason,
                            people.n_invalid, people.n_candidates, person.centroid, people.examined)

    # --- the pure step ----------------------------------------------------------------------------

    def _none(self, n: int, world_points, reason: str, n_invalid: int = 0, n_candidates: int = 0,
              examined: np.ndarray | None = None) -> PeopleSegmentation:
        return PeopleSegmentation(world_points, (), n, reason, n_invalid, n_candidates, examined)

    def _candidates(self, s_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(world points (M, 3), valid (M,), candidate (M,)) of returns ``s_points`` (M, 3): valid
        are the finite, non-zero rows; candidates the valid ones nearer than the room and above
        the floor."""
        with np.errstate(invalid="ignore", over="ignore"):
            # (R (3, M)).T: numpy's (M, 3) @ (3, 3) takes a path several times slower
            world_points = (self._R.T @ s_points.T).T + self._t  # (M, 3)
            r2 = squared_ranges(s_points)  # (M,) non-finite iff a coordinate is
        ok = np.isfinite(r2) & (r2 > 0)
        background = self.calibration.background
        if background is None:
            candidate = ok.copy()
        elif ok.all():
            candidate = background.foreground_mask(s_points)
        else:
            candidate = np.zeros(len(s_points), dtype=bool)
            candidate[ok] = background.foreground_mask(s_points[ok])
        if self._has_floor:
            candidate &= world_points[:, 1] > self.config.floor_clearance
        return world_points, ok, candidate

    def segment(self, s_points, priors: tuple[Prior, ...] | list[Prior] = ()) -> PeopleSegmentation:
        """Every candidate person in one frame of returns ``s_points`` (N, 3, sensor frame), given
        the tracker's ``priors`` of the people it follows (their predicted places split two
        people who touch; their wedges say where a thinned frame looks closely). Nothing is
        remembered from one call to the next."""
        return self._segment(s_points, tuple(priors), thin=True)

    def _segment(self, s_points, priors: tuple[Prior, ...], *, thin: bool) -> PeopleSegmentation:
        """``segment``; ``thin`` False examines the followed people's frame at the full stride and
        wedge budget (the second look at a frame the thin one found no one in)."""
        s_points = np.asarray(s_points, dtype=np.float32)
        if s_points.size == 0:
            return self._none(0, np.zeros((0, 3), np.float32), "empty frame")
        if s_points.ndim != 2 or s_points.shape[1] != 3:
            raise CalibrationError(f"frame has shape {s_points.shape}, expected (N, 3) points")
        c = self.config
        n = len(s_points)
        k = stride(n, c.max_returns)
        wedges = [p for p in priors if p.s_wedge is not None] if k > 1 else []
        first = 0  # the first examined row that came from the wedges
        if k == 1:
            look, tracked = None, False  # look: the frame index of each examined return (None: row i is return i)
            world_points, ok, candidate = self._candidates(s_points)
        else:  # a dense frame: every k-th return, and around where the people were (calibration.thinning)
            look, world_points, ok, candidate, tracked, first = self._examine(s_points, k, thin, wedges)
        n_invalid = int(len(ok) - ok.sum())
        dropped = f" ({n_invalid} NaN/inf/zero returns dropped)" if n_invalid else ""
        if n_invalid == len(ok):
            return self._none(n, world_points, f"no valid returns{dropped}", n_invalid, examined=look)
        index = np.flatnonzero(candidate)  # rows of world_points
        groups = [] if len(index) == 0 else self._people(world_points[index], priors)
        if not groups and tracked:
            # not in the wedges nor the thin stride (a person cut by the field of view, a jump,
            # someone new): this frame is looked at again with the full stride and wedge budget,
            # and if that finds no one either, searched as if no one were followed (the stride's
            # candidates seed their gaps; a jumped person is outside the wedge)
            if not thin:
                priors = tuple(dataclasses.replace(p, s_wedge=None) for p in priors)
            return self._segment(s_points, priors, thin=False)
        if len(index) == 0:
            return self._none(n, world_points, f"only background{dropped}", n_invalid, examined=look)
        n_candidates = len(index)
        if not groups:
            return self._none(n, world_points, f"no plausible person among {len(index)} foreground returns{dropped}",
                              n_invalid, n_candidates, examined=look)
        people = []
        for members, prior in groups:
            rows = index[members]
            s_wedge, budget = None, c.roi_returns
            if k > 1:
                g_normals = wedge_normals(world_points[rows], self._t, c.roi_pad)
                if not tracked and g_normals is not None and len(rows) < c.n_points and c.roi_returns > 0:
                    look, world_points, ok, rows = self._grow_in_wedge(s_points, k, g_normals, look, world_points,
                                                                       ok, rows)
                    g_normals = wedge_normals(world_points[rows], self._t, c.roi_pad)
                s_wedge = None if g_normals is None else g_normals @ self._R.T  # normals in the sensor frame
                if tracked and prior >= 0 and priors[prior].s_wedge is not None:
                    budget = self._next_wedge_budget(rows, first, s_points[look[first:]], priors[prior].s_wedge)
            if c.regrow_radius > 0:
                rows = np.concatenate([rows, self._regrow(world_points, rows, ok)])
            g_person = world_points[rows]
            lo, hi = _box(g_person)
            centroid = g_person.T.copy().sum(axis=1) / len(g_person)  # (3,) the mean (see _box)
            people.append(PersonCluster(rows, g_person, centroid.astype(np.float64), lo, hi, prior, s_wedge, budget))
        if c.regrow_radius > 0 and len(people) > 1:  # a return regrown into two people stays the first's
            taken = np.zeros(len(world_points), dtype=bool)
            kept = []
            for p in people:
                rows = p.rows[~taken[p.rows]]
                taken[rows] = True
                kept.append(dataclasses.replace(p, rows=rows, g_points=world_points[rows]) if len(rows) < len(
                    p.rows) else p)
            people = kept
        return PeopleSegmentation(world_points, tuple(people), n, f"ok{dropped}", n_invalid, n_candidates, look)

    def _examine(self, s_points: np.ndarray, k: int, thin: bool,
                 wedges: list[Prior]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, int]:
        """(frame indices (M,), world points (M, 3), valid (M,), candidate (M,), tracked, first) of
        the returns a thinned frame examines: every k-th, then the wedges around the people
        followed (tracked; ``thin``: the stride at ``follow_returns`` and each wedge's sized
        budget; rows from ``first`` on are the wedges'), or the stride candidates' gaps when no
        one is followed."""
        c = self.config
        n = len(s_points)
        if wedges:
            # the wedges hold the people; the stride only watches the rest of the room
            k = max(k, stride(n, c.follow_returns)) if thin else k
            look, s_look = np.arange(0, n, k), s_points[::k]
            fines = [self._in_wedge(s_points, k, p.s_wedge, s_look, p.wedge_budget if thin else c.roi_returns)
                     for p in wedges]
            fine = fines[0] if len(fines) == 1 else np.unique(np.concatenate(fines))
            world_points, ok, candidate = self._candidates(np.concatenate([s_look, s_points[fine]]))
            look = np.concatenate([look, fine])
            # someone new, outside the wedges: the stride's candidates there seed their gaps, as on a
            # frame that follows no one (the thinned stride alone leaves too few returns on them)
            seeds = np.flatnonzero(candidate[: len(s_look)])
            if c.roi_returns > 0 and len(seeds):
                outside = np.ones(len(seeds), dtype=bool)
                for p in wedges:
                    outside &= ~in_wedge(s_look[seeds], p.s_wedge)
                extra = _gaps(seeds[outside], k, n, c.roi_returns) if outside.any() else seeds[:0]
                if len(extra):
                    parts = zip((look, world_points, ok, candidate), (extra, *self._candidates(s_points[extra])))
                    look, world_points, ok, candidate = (np.concatenate(pair) for pair in parts)
            return look, world_points, ok, candidate, True, len(s_look)
        look, s_look = np.arange(0, n, k), s_points[::k]
        world_points, ok, candidate = self._candidates(s_look)
        if c.roi_returns > 0 and candidate.any():
            # no person to follow: the stride's candidates are seeds, and the returns between
            # them and their stride neighbours are examined too (a far person on a 360-degree
            # sensor is a dozen stride returns, too few to be a plausible cluster alone)
            fine = _gaps(np.flatnonzero(candidate), k, n, c.roi_returns)
            if len(fine):
                parts = zip((look, world_points, ok, candidate), (fine, *self._candidates(s_points[fine])))
                look, world_points, ok, candidate = (np.concatenate(pair) for pair in parts)
        return look, world_points, ok, candidate, False, len(look)

    def _grow_in_wedge(self, s_points, k, g_normals, look, world_points, ok, index):
        """A person found with fewer returns than the network takes, on a frame that followed no
        one: their wedge's candidates inside their box grown by ``roi_pad`` join them. Returns
        (look, world_points, ok, index) with those returns appended."""
        c = self.config
        fine = self._in_wedge(s_points, k, g_normals @ self._R.T)
        if not len(fine):
            return look, world_points, ok, index
        w_fine, ok_fine, candidate = self._candidates(s_points[fine])
        person = world_points[index]
        lo, hi = _box(person)
        lo, hi = lo - c.roi_pad, hi + c.roi_pad
        with np.errstate(invalid="ignore"):
            candidate &= ((w_fine >= lo) & (w_fine <= hi)).all(axis=1)
        index = np.concatenate([index, len(look) + np.flatnonzero(candidate)])
        return (np.concatenate([look, fine]), np.concatenate([world_points, w_fine]), np.concatenate([ok, ok_fine]),
                index)

    def _next_wedge_budget(self, rows: np.ndarray, first: int, s_fine: np.ndarray, s_wedge: np.ndarray) -> int:
        """The wedge's budget for the next frame, from this one's person (``rows`` of the examined
        returns; those from ``first`` on, sensor points ``s_fine``, came from the wedges, the
        person's own ``s_wedge`` among them): enough that about ``person_returns`` of its sample
        are the person's, at most ``roi_returns``. A near person on a depth camera fills half its
        wedge, and twice the returns the network samples from cost clustering time for nothing; a
        far one on a sparse sensor keeps the whole budget."""
        c = self.config
        share = int(np.count_nonzero(rows >= first))  # the person's returns the wedges gave
        count = int(np.count_nonzero(in_wedge(s_fine, s_wedge)))  # the returns its own wedge gave
        if c.person_returns <= 0 or share == 0 or count == 0:
            return c.roi_returns
        return int(np.clip(-(-c.person_returns * count // share), min(c.person_returns, c.roi_returns), c.roi_returns))

    def _in_wedge(self, s_points: np.ndarray, k: int, s_normals: np.ndarray,
                  s_stride: np.ndarray | None = None, budget: int | None = None) -> np.ndarray:
        """Frame indices of returns in the wedge ``s_normals`` (K, 3, sensor frame) that the
        stride ``k`` does not take: at most ``budget`` (default ``roi_returns``), evenly spaced.

        A frame of up to ``ORDERED_ABOVE`` x ``max_returns`` returns has every return tested (two
        dot products each). A larger one has the test run on the stride's returns, and then on the
        k - 1 returns after each one in the wedge and after the one before it: in a frame sent in
        ray order (ring by ring, image row by row, as the drivers of such dense sensors send
        them) the wedge's returns lie between those. Either way at most twice the budget of them
        is gathered and tested. ``s_stride`` may pass ``s_points[::k]`` when the caller has it.
        """
        n = len(s_points)
        budget = self.config.roi_returns if budget is None else budget
        if n <= ORDERED_ABOVE * self.config.max_returns:
            fine = np.flatnonzero(in_wedge(s_points, s_normals))
            fine = fine[fine % k != 0]
            return fine[:: stride(len(fine), budget)]
        s_stride = s_points[::k] if s_stride is None else s_stride
        fine = _gaps(np.flatnonzero(in_wedge(s_stride, s_normals)), k, n, 2 * budget)
        fine = fine[in_wedge(s_points[fine], s_normals)]
        return fine[:: stride(len(fine), budget)]

    def _regrow(self, world_points: np.ndarray, index: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Rows of ``world_points`` (M, 3), valid (``ok``) and not the person's rows ``index``,
        within ``regrow_radius`` of the person's returns and above the floor: the lower legs a
        noisy depth camera puts within its background margin of the floor behind them, and
        returns the clustering cut off. Twice, so a second ring of returns can join the first."""
        c = self.config
        r = c.regrow_radius
        person = world_points[index]
        lo, hi = _box(person)
        lo, hi = lo - r, hi + r
        if self._has_floor:
            lo[1] = max(lo[1], c.floor_clearance)
        w = world_points.T  # (3, M): one row a coordinate, compared a row at a time
        with np.errstate(invalid="ignore"):
            keep = ok & (w[0] >= lo[0]) & (w[0] <= hi[0]) & (w[2] >= lo[2]) & (w[2] <= hi[2]) & (w[1] > lo[1]) & (
                w[1] <= hi[1])
        keep[index] = False
        pool = np.flatnonzero(keep)
        grown = []
        for _ in range(2):
            if not len(pool) or not len(person):
                break
            distance, _ = cKDTree(person).query(world_points[pool], k=1, distance_upper_bound=r)
            near = distance <= r
            grown.append(pool[near])
            person, pool = world_points[pool[near]], pool[~near]
        return np.concatenate(grown) if grown else pool[:0]

    # ---------------------------------------------------------------------------------------

    def _cluster(self, g_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DBSCAN labels (M,), -1 for noise; also each point's voxel (M,) and the voxels'
        representative points (V, 3).

        DBSCAN's cost grows with the number of neighbours within ``eps``, which a near person has
        by the hundred; so it runs on one representative point per ``cluster_voxel`` cube, and each
        point takes its voxel's label. A dense near person still leaves many voxels, so the voxel
        grows (x1.6, twice at most) until at most ``max_reps`` remain: a near body is dense enough
        not to fall apart at 8-13 cm, and a far one (sparse, few voxels) keeps the fine grid. Very
        large candidate sets (no background model) are then cut to ``max_cluster_points``
        representatives; the rest take their nearest one's label.
        """
        c = self.config
        voxel, reps = np.arange(len(g_points)), g_points
        size = c.cluster_voxel
        if size > 0:
            # the box once, not per voxel size: floor is monotonic, so floor(lo / size) is the
            # smallest key (an axis-0 reduction of an (M, 3) array costs tens of µs)
            columns = g_points.T.copy()  # (3, M)
            lo, hi = columns.min(axis=1), columns.max(axis=1)
        for _ in range(3 if size > 0 else 0):
            key_lo = np.floor(lo / size).astype(np.int64)
            dims = np.floor(hi / size).astype(np.int64) - key_lo + 1
            keys = np.floor(columns / size).astype(np.int64) - key_lo[:, None]  # (3, M)
            flat = (keys[0] * dims[1] + keys[1]) * dims[2] + keys[2]
            _, first, voxel = np.unique(flat, return_index=True, return_inverse=True)
            voxel = voxel.ravel()
            reps = g_points[first]
            if len(reps) <= c.max_reps:
                break
            size *= 1.6
        if len(reps) > c.max_cluster_points:
            # a fresh generator each frame: the step remembers nothing
            pick = np.random.default_rng(c.seed).choice(len(reps), c.max_cluster_points, replace=False)
            labels = self._dbscan(reps[pick])
            distance, nearest = cKDTree(reps[pick]).query(reps, k=1)
            labels = np.where(distance <= c.eps, labels[nearest], -1)
        else:
            labels = self._dbscan(reps)
        return labels[voxel], voxel, reps

    def _dbscan(self, g_points: np.ndarray) -> np.ndarray:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(g_points.astype(np.float64)))
        return np.asarray(cloud.cluster_dbscan(eps=self.config.eps, min_points=self.config.min_points))

    def _plausible(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        c = self.config
        width = float(np.hypot(hi[0] - lo[0], hi[2] - lo[2]))
        return hi[1] - lo[1] >= c.min_height_extent and hi[1] <= c.max_top and width <= c.max_width

    def _people(self, g_points: np.ndarray, priors: tuple[Prior, ...]) -> list[tuple[np.ndarray, int]]:
        """Every person in the candidate returns ``g_points`` (M, 3): [(indices into g_points, the
        prior that claimed it or -1)], the claimed first (in the priors' order), then by the size of
        the cluster each grew from.

        Clusters of a person's size are people; each prior claims those whose box holds its
        prediction, else the nearest within its gate (``follow_gate``), but never
        one it is predicted behind (``_behind``: hidden by it, not part of it).
        Fragments (an arm cut off by self-occlusion) within ``merge_gap`` of a person's box join
        it while the whole keeps a person's size, unless different priors claim them. A cluster
        that two priors claim (two people touching) is split between them (``_split_by_priors``);
        an unclaimed one with two heads apart is split where the heads part (``_split_by_heads``).
        """
        c = self.config
        if len(g_points) < c.min_cluster_points:
            return []
        labels, voxel, reps = self._cluster(g_points)
        n_labels = int(labels.max()) + 1 if len(labels) else 0
        if n_labels == 0:
            return []
        order = np.argsort(labels, kind="stable")
        counts = np.bincount(labels[labels >= 0], minlength=n_labels)
        starts = np.concatenate([[0], np.cumsum(counts)]) + int((labels < 0).sum())
        # every cluster's box and centroid in one reduceat each, along the rows of a (3, M) copy
        columns = g_points[order].T.copy()  # (3, M) sorted by label, the noise first
        first = starts[:-1]
        los = np.minimum.reduceat(columns, first, axis=1).T  # (L, 3)
        his = np.maximum.reduceat(columns, first, axis=1).T
        centroids = (np.add.reduceat(columns.astype(np.float64), first, axis=1) / counts).T[:, [0, 2]]  # (L, 2)
        members = [order[starts[k] : starts[k + 1]] for k in range(n_labels)]
        sized = [k for k in range(n_labels) if counts[k] >= c.min_cluster_points and self._plausible(los[k], his[k])]
        if not sized:
            return []
        claims: dict[int, list[int]] = {}
        for j, prior in enumerate(priors):
            at = np.asarray(prior.centroid, dtype=np.float64)
            # a person predicted in a cluster's shadow (behind it from the sensor) is hidden by it, not in it
            open_ = [k for k in sized if not self._behind(at, los[k], his[k])]
            # every cluster whose box holds the prediction (people touching make one), else the nearest
            inside = [k for k in open_ if (los[k][[0, 2]] - CLAIM_PAD <= at).all() and (at <= his[k][[0, 2]]
                                                                                      + CLAIM_PAD).all()]
            if not inside and open_:
                distance = np.linalg.norm(centroids[open_] - at, axis=1)
                i = int(np.argmin(distance))
                inside = [open_[i]] if distance[i] <= follow_gate(c.max_jump, prior.unseen) else []
            for k in inside:
                claims.setdefault(k, []).append(j)
        # people: [lo, hi, [cluster indices], [prior indices]]; the claimed ones first, then by size
        people: list[list] = []
        rank = sorted(sized, key=lambda k: (min(claims.get(k, [len(priors)])), -counts[k]))
        for k in rank:
            gaps = [float(np.linalg.norm(np.maximum(0.0, np.maximum(los[k] - p[1], p[0] - his[k])))) for p in people]
            target = None
            for i in np.argsort(gaps) if gaps else []:
                p = people[i]
                if gaps[i] > c.merge_gap:
                    break
                if claims.get(k) and p[3] and not set(claims[k]) & set(p[3]):
                    continue  # two people the priors know apart
                if self._plausible(np.minimum(p[0], los[k]), np.maximum(p[1], his[k])):
                    target = p
                    break
            if target is None:
                people.append([los[k].copy(), his[k].copy(), [k], list(claims.get(k, []))])
            else:
                target[0], target[1] = np.minimum(target[0], los[k]), np.maximum(target[1], his[k])
                target[2].append(k)
                target[3].extend(j for j in claims.get(k, []) if j not in target[3])
        # the fragments too small to be a person join the nearest one within merge_gap
        small = [k for k in range(n_labels) if k not in set(sized)]
        for k in small:
            gaps = [float(np.linalg.norm(np.maximum(0.0, np.maximum(los[k] - p[1], p[0] - his[k])))) for p in people]
            for i in np.argsort(gaps):
                p = people[i]
                if gaps[i] > c.merge_gap:
                    break
                new_lo, new_hi = np.minimum(p[0], los[k]), np.maximum(p[1], his[k])
                if self._plausible(new_lo, new_hi):
                    p[0], p[1] = new_lo, new_hi
                    p[2].append(k)
                    break
        out: list[tuple[np.ndarray, int]] = []
        for _lo, _hi, parts, claimed in people:
            person = np.concatenate([members[k] for k in parts]) if len(parts) > 1 else members[parts[0]]
            if len(claimed) > 1:
                out.extend(self._split_by_priors(g_points, person, [priors[j] for j in claimed], claimed))
            elif claimed:
                out.append((person, claimed[0]))
            else:
                out.extend((part, -1) for part in self._split_by_heads(g_points, person))
        out = [(self._without_strays(part, voxel, reps), prior) for part, prior in out]
        return [(part, prior) for part, prior in out if len(part)]

    def _behind(self, at: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Is world (x, z) ``at`` in the shadow of the box ``lo``..``hi`` (3,): farther from the
        sensor than its farthest corner, within the azimuths of its corners?"""
        sensor = self._t[[0, 2]].astype(np.float64)
        corners = np.array([[lo[0], lo[2]], [lo[0], hi[2]], [hi[0], lo[2]], [hi[0], hi[2]]]) - sensor  # (4, 2)
        d = at - sensor
        reach = float(np.hypot(*d))
        if reach <= float(np.hypot(corners[:, 0], corners[:, 1]).max()) or reach < 1e-6:
            return False
        # the corners' azimuths relative to the prediction's: inside when they lie on both sides
        side = corners[:, 0] * d[1] - corners[:, 1] * d[0]
        ahead = corners @ d > 0
        return bool(ahead.all() and side.min() <= 0.0 <= side.max())

    def _split_by_priors(self, g_points: np.ndarray, person: np.ndarray, priors: list[Prior],
                         claimed: list[int]) -> list[tuple[np.ndarray, int]]:
        """One cluster that several people's priors claim (people touching: a hug, a handshake),
        split among them: each return to the nearest of their centres in x, z, the centres
        starting at the predictions and moved to their parts' means (three Lloyd steps). A part
        too small or not of a person's shape goes to the nearest other one."""
        c = self.config
        xz = g_points[person][:, [0, 2]].astype(np.float64)  # (P, 2)
        centres = np.array([np.asarray(p.centroid, dtype=np.float64) for p in priors])  # (K, 2)
        for _ in range(3):
            nearest = np.argmin(((xz[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
            for j in range(len(centres)):
                if (nearest == j).any():
                    centres[j] = xz[nearest == j].mean(axis=0)
        nearest = np.argmin(((xz[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
        keep = []
        for j in range(len(centres)):
            part = person[nearest == j]
            if len(part) >= c.min_cluster_points and self._plausible(*_box(g_points[part])):
                keep.append(j)
        if len(keep) < 2:
            mean = xz.mean(axis=0)
            best = min(range(len(centres)), key=lambda j: float(np.linalg.norm(np.asarray(priors[j].centroid) - mean)))
            return [(person, claimed[best])]
        nearest = np.array(keep)[np.argmin(((xz[:, None, :] - centres[keep][None]) ** 2).sum(axis=2), axis=1)]
        return [(person[nearest == j], claimed[j]) for j in keep]

    def _split_by_heads(self, g_points: np.ndarray, person: np.ndarray) -> list[np.ndarray]:
        """A cluster no prior claims, cut in two where the tops of two people part: along its
        main horizontal axis, the highest return of each ``HEAD_BIN`` slice gives a skyline; two
        peaks at least ``HEAD_APART`` apart, both above ``HEAD_MIN``, with the skyline between
        them ``HEAD_DIP`` below the lower and nothing under the cut within ``FEET_GAP`` of the floor,
        are two people (one person's raised hands are peaks too, but a leg stands under the dip
        between hand and head). Else the cluster as is."""
        c = self.config
        g = g_points[person].astype(np.float64)
        xz = g[:, [0, 2]] - g[:, [0, 2]].mean(axis=0)
        if len(g) < 2 * c.min_cluster_points:
            return [person]
        _, _, vt = np.linalg.svd(xz, full_matrices=False)
        along = xz @ vt[0]  # (P,) m along the main axis
        if along.max() - along.min() < HEAD_APART:
            return [person]
        bins = np.floor((along - along.min()) / HEAD_BIN).astype(np.int64)
        sky = np.full(int(bins.max()) + 1, -np.inf)
        np.maximum.at(sky, bins, g[:, 1])
        ground = np.full(len(sky), np.inf)  # the lowest return of each slice
        np.minimum.at(ground, bins, g[:, 1])
        apart = int(round(HEAD_APART / HEAD_BIN))
        # the cuts: slices with no return within FEET_GAP of the floor (no one's leg under them)
        cuttable = np.isfinite(sky) & (ground >= FEET_GAP)
        inner = sky[1:-1]
        peaks = [i + 1 for i in np.flatnonzero((inner >= sky[:-2]) & (inner >= sky[2:]) & (inner >= HEAD_MIN))]
        best = None
        for a in peaks:
            for b in peaks:
                if b < a + apart:
                    continue
                cuts = np.flatnonzero(cuttable[a + 1 : b]) + a + 1
                if not len(cuts):
                    continue
                cut = int(cuts[np.argmin(sky[cuts])])
                depth = min(sky[a], sky[b]) - sky[cut]
                if depth >= HEAD_DIP and (best is None or depth > best[0]):
                    best = (depth, cut)
        if best is None:
            return [person]
        parts = [person[bins < best[1]], person[bins >= best[1]]]
        # and each part stands on the floor (one person's arm, cut off at the shoulder, does not)
        if all(len(p) >= c.min_cluster_points and self._plausible(*_box(g_points[p]))
               and g_points[p][:, 1].min() < FEET_GAP for p in parts):
            return parts
        return [person]

    def _without_strays(self, person: np.ndarray, voxel: np.ndarray, reps: np.ndarray) -> np.ndarray:
        """``person`` less its statistical outliers, found on the voxel representatives: as good
        at finding strays, a fraction of the cost."""
        c = self.config
        if c.nb_neighbors <= 0:
            return person
        person_voxels = np.unique(voxel[person])
        if len(person_voxels) <= c.nb_neighbors + 1:
            return person
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reps[person_voxels].astype(np.float64)))
        _, kept = cloud.remove_statistical_outlier(nb_neighbors=c.nb_neighbors, std_ratio=c.std_ratio)
        keep_voxel = np.zeros(len(reps), dtype=bool)
        keep_voxel[person_voxels[np.asarray(kept, dtype=np.int64)]] = True
        return person[keep_voxel[voxel[person]]]
