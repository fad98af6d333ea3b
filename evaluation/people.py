"""Several people: simulate performers on a layout (``sim.people``), track them live, score each.

``evaluate_people(clips, ...)`` simulates the take once with everyone and once per performer with
that performer alone (the same paths, room, mount and noise draws; the others not cast), runs the
live tracker on each (``tracker.LiveTracker``: up to as many people as performers together, one
alone), and scores, per performer:

- **matching**: each frame, the ground-truth people with any return and the people tracked are
  paired at the least total pelvis distance (``linear_sum_assignment``), a pair within
  ``MATCH_M``;
- **visible** frames: the performer has at least ``VISIBLE_SHARE`` of the returns they have in
  the same frame alone; the others are **hidden** frames (one hides the other), scored apart;
- **tracked %**: of the visible frames, those where someone tracked is paired with them;
- **identity switches**: the times the id paired with a performer changes from one paired frame
  to the next;
- **MJPE** (the paper's, ``model.metrics``) on the visible paired frames, beside the same
  performer's MJPE alone on those frames, and on the hidden paired frames;
- **false people**: a tracked person paired with no performer; their longest run, in frames and
  seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

MATCH_M = 0.5  # m, pelvis to pelvis: farther is not the same person
VISIBLE_SHARE = 0.5  # of the returns the performer has alone in the same frame


def _clip_world(pose, R: np.ndarray, t: np.ndarray, skeleton) -> dict:
    """A pose in the calibrated world -> positions, rotations, root, contacts in the clip's world."""
    from model.kinematics import forward_kinematics
    from model.pose import local_translations
    from model.rotations import quat_from_matrix, quat_mul

    rots = pose.rotations.copy()
    rots[1] = quat_mul(quat_from_matrix(R), rots[1])
    root = R @ pose.root_position + t
    l_trans = local_translations(root, rots, pose.offsets, root="origin")
    return {"positions": forward_kinematics(skeleton.parents, l_trans, rots)[0], "rotations": rots, "root": root,
            "contacts": pose.contacts}


def track_session(session, tracker_factory, max_people: int):
    """Calibrate from the empty frames, run a fresh tracker on the rest -> (results, R, t) with
    (R, t) the calibrated world -> the clip's."""
    from calibration.policy import calibrate_session

    frames = session.frames()
    E = session.empty_frames
    calibration = calibrate_session(frames[:E], session)
    tracker = tracker_factory(calibration, max_people)
    results = list(tracker.run(frames[E:], session.timestamps[E:]))
    T = session.T_world_sensor @ np.linalg.inv(calibration.T_world_sensor)
    return results, T[:3, :3], T[:3, 3]


def evaluate_people(clips: list, tracker_factory, *, layout: str = "cross", seed: int = 0, profile: str = "mlx",
                    body: str = "original", empty_frames: int = 10) -> dict:
    """Score a take of ``len(clips)`` performers (see the module docstring). ``tracker_factory
    (calibration, max_people) -> LiveTracker`` makes a fresh tracker."""
    from formats.session_file import SessionFile
    from model.metrics import MetricAccumulator
    from model.skeleton import bandai_skeleton
    from sim.people import PeopleRig, people_session_arrays

    n = len(clips)
    rig = PeopleRig(clips, layout=layout, seed=seed, empty_frames=empty_frames, bodies=body, profile=profile)
    together = SessionFile(people_session_arrays(rig))
    alone = [SessionFile(people_session_arrays(PeopleRig(clips, layout=layout, seed=seed, empty_frames=empty_frames,
                                                         bodies=body, profile=profile, only=i))) for i in range(n)]
    sk = bandai_skeleton()
    E, F = together.empty_frames, together.n_frames - together.empty_frames
    rate = rig.spec.rate_hz

    def counts(sf):  # (F, n) returns of each performer per clip frame
        off, person = sf.offsets, np.asarray(sf["person"])
        return np.array([[np.count_nonzero(person[off[k]:off[k + 1]] == i + 1) for i in range(n)]
                         for k in range(E, sf.n_frames)])

    seen = counts(together)
    seen_alone = np.stack([counts(sf)[:, i] for i, sf in enumerate(alone)], axis=1)
    visible = (seen_alone > 0) & (seen >= VISIBLE_SHARE * seen_alone)
    hidden = (seen_alone > 0) & ~visible
    gt_root = np.asarray(together["people_gt_root_positions"])[:, E:]  # (n, F, 3)

    results, R, t = track_session(together, tracker_factory, n)
    pred = [[None] * F for _ in range(n)]  # the pose paired with performer i at frame k, clip world
    ids = np.zeros((n, F), dtype=np.int64)  # 0: no one
    false_runs: dict[int, list[int]] = {}  # tracked id -> frames it was paired with no one
    for k, res in enumerate(results):
        people = [p for p in res.people if p.pose is not None]
        present = [i for i in range(n) if seen[k, i] > 0 or hidden[k, i]]
        paired = set()
        if people and present:
            cost = np.array([[float(np.linalg.norm(R @ p.pose.root_position + t - gt_root[i, k])) for p in people]
                             for i in present])
            for a, b in zip(*linear_sum_assignment(cost), strict=True):
                if cost[a, b] <= MATCH_M:
                    i, p = present[a], people[b]
                    ids[i, k] = p.person
                    pred[i][k] = _clip_world(p.pose, R, t, sk)
                    paired.add(p.person)
        for p in people:
            if p.person not in paired:
                false_runs.setdefault(p.person, []).append(k)

    names = [getattr(c, "name", None) or (Path(c).name if isinstance(c, str | Path) else f"clip {i + 1}")
             for i, c in enumerate(clips)]
    out = {"layout": layout, "profile": profile, "frames": F, "rate_hz": rate, "clips": names, "performers": []}
    for i in range(n):
        alone_results, Ra, ta = track_session(alone[i], tracker_factory, 1)
        gt = {key: np.asarray(together[f"people_gt_{key}"])[i, E:] for key in ("joint_positions", "rotations",
                                                                               "root_positions", "contacts")}
        gt = {"positions": gt["joint_positions"], "rotations": gt["rotations"], "root": gt["root_positions"],
              "contacts": gt["contacts"]}

        def stacked(poses):
            filler = {"positions": np.zeros((sk.n_joints, 3)), "rotations": np.tile([0.0, 0, 0, 1], (sk.n_joints, 1)),
                      "root": np.zeros(3), "contacts": np.zeros(2)}
            return {key: np.stack([(p or filler)[key] for p in poses]) for key in filler}

        mine = [pred[i][k] for k in range(F)]
        theirs = [None if r.pose is None else _clip_world(r.pose, Ra, ta, sk) for r in alone_results]
        has_mine = np.array([p is not None for p in mine])
        has_alone = np.array([p is not None for p in theirs])
        scored = visible[:, i] & has_mine & has_alone

        def mjpe(poses, valid, gt=gt):
            if not valid.any():
                return float("nan")
            acc = MetricAccumulator(fps=rate)
            acc.add(stacked(poses), {**gt, "valid": valid})
            return float(acc.result()["joint_pos_cm"])

        track = ids[i][ids[i] > 0]
        switches = int(np.count_nonzero(track[1:] != track[:-1])) if len(track) > 1 else 0
        n_visible = int(visible[:, i].sum())
        out["performers"].append({
            "performer": i + 1,
            "visible_frames": n_visible, "hidden_frames": int(hidden[:, i].sum()),
            "tracked_pct": 100.0 * float((visible[:, i] & has_mine).sum()) / max(n_visible, 1),
            "missed_frames": int((visible[:, i] & ~has_mine).sum()),
            "identity_switches": switches, "ids": sorted(set(track.tolist())),
            "mjpe_cm": mjpe(mine, scored), "mjpe_alone_cm": mjpe(theirs, scored),
            "mjpe_hidden_cm": mjpe(mine, hidden[:, i] & has_mine),
            "alone_tracked_pct": 100.0 * float((visible[:, i] & has_alone).sum()) / max(n_visible, 1),
        })
    longest = max((_longest_run(frames) for frames in false_runs.values()), default=0)
    out["false_people"] = len(false_runs)
    out["false_longest_frames"] = longest
    out["false_longest_s"] = longest / rate
    out["identity_switches"] = sum(p["identity_switches"] for p in out["performers"])
    return out


def _longest_run(frames: list[int]) -> int:
    best = run = 0
    last = None
    for k in frames:
        run = run + 1 if last is not None and k == last + 1 else 1
        best, last = max(best, run), k
    return best


def format_people(result: dict) -> str:
    clips = ", ".join(map(str, result.get("clips", [])))
    lines = [f"{len(result['performers'])} performers ({clips}), layout {result['layout']}, {result['profile']}, "
             f"{result['frames']} frames at {result['rate_hz']:g} Hz: identity switches {result['identity_switches']}, "
             f"false people {result['false_people']} (longest {result['false_longest_frames']} frames, "
             f"{result['false_longest_s']:.2f} s)"]
    for p in result["performers"]:
        ratio = p["mjpe_cm"] / p["mjpe_alone_cm"] if p["mjpe_alone_cm"] else float("nan")
        lines.append(f"  performer {p['performer']} (ids {p['ids']}): tracked {p['tracked_pct']:.1f} % of "
                     f"{p['visible_frames']} visible frames ({p['missed_frames']} missed; alone "
                     f"{p['alone_tracked_pct']:.1f} %), switches {p['identity_switches']}, MJPE {p['mjpe_cm']:.2f} cm "
                     f"vs {p['mjpe_alone_cm']:.2f} alone (x{ratio:.2f}); {p['hidden_frames']} hidden frames: "
                     f"MJPE {p['mjpe_hidden_cm']:.2f} cm")
    return "\n".join(lines)
