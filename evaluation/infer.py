"""`movin infer`: the live tracker offline, on a session file or a recording; writes BVH.

It runs the same `tracker.LiveTracker` as a live session (segmentation, model, smoothing, IK and the
rule for losing and finding the person), frame by frame and causally, so its poses are the live
poses (tests/test_infer_live.py holds them to a live session's, frame for frame). Its input is any
SOURCE of `sensors` that is a file, a plain `.npz` session or `.mcap` recording path included.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.session_file import SessionFile
from model.pose import PoseFrame, local_translations, stack_poses
from tracker import LOST_AFTER, FrameResult, LiveTracker, build_tracker

# ---- inputs ---------------------------------------------------------------------------------


@dataclass
class FrameSource:
    """Frames of a session file or a recording, in the sensor frame."""

    frames: list[np.ndarray]
    timestamps: np.ndarray
    empty_frames: int  # leading frames of the empty room (0 for recordings)
    session: SessionFile | None  # the session file, when it is one
    calibration: object | None = None  # the recording's own calibration, when it holds one


def load_source(spec: str | Path) -> FrameSource:
    """Every frame of a session file, a recording, or any SOURCE of ``sensors`` that is a file
    (``ros:BAG``, ``pcd:DIR``, ...; ``sim:CLIP.bvh`` plays its clip once)."""
    from formats.sources import SourceError
    from sensors import open_source

    spec = str(spec)
    try:
        source = open_source(spec, paths=True)
        if source.live:
            raise SourceError(f"{spec}: a live device; `movin infer` reads files (record it, or use movin serve)")
        if hasattr(source, "play_once"):
            source.play_once()
        frames = list(source.frames())
    except SourceError as e:
        raise ValueError(str(e)) from None
    if not frames:
        raise ValueError(f"{spec}: no frames ({source.stats})")
    if source.stats.malformed:
        print(f"infer: {spec}: skipped {source.stats.malformed} malformed messages ({source.stats.notes[0]})",
              file=sys.stderr)
    calibration = getattr(source, "calibration", None)
    if calibration is not None:
        from calibration.store import Calibration

        calibration = Calibration.from_dict(calibration)
    return FrameSource([f.points for f in frames], np.array([f.timestamp for f in frames]),
                       int(getattr(source, "empty_frames", 0) or 0), getattr(source, "session", None), calibration)


def source_calibration(src: FrameSource, calibration_path: str | Path | None):
    from calibration.store import Calibration

    if calibration_path:
        return Calibration.load(calibration_path)
    if src.calibration is not None:
        return src.calibration
    if src.empty_frames <= 0:
        raise ValueError("the input has no empty-room frames to calibrate from: pass --calibration FILE")
    from calibration.policy import calibrate_session

    return calibrate_session(src.frames[: src.empty_frames], src.session)  # any scan pattern (formats.profiles)


def _pose_json(pose: PoseFrame) -> dict:
    return {"root_position": pose.root_position.tolist(), "rotations": pose.rotations.tolist(),
            "offsets": pose.offsets.tolist(), "contacts": pose.contacts.tolist(),
            "positions": pose.positions.tolist()}


def person_poses(results: list[FrameResult]) -> dict[int, tuple[int, list[PoseFrame | None]]]:
    """{person id: (index of their first frame, their pose in each frame from it to their last)}."""
    frames: dict[int, dict[int, PoseFrame]] = {}
    for k, r in enumerate(results):
        for p in r.people:
            if p.pose is not None:
                frames.setdefault(p.person, {})[k] = p.pose
    out = {}
    for person, poses in sorted(frames.items()):
        first, last = min(poses), max(poses)
        out[person] = (first, [poses.get(k) for k in range(first, last + 1)])
    return out


def _write_people(args, src: FrameSource, results: list[FrameResult]) -> int:
    """``--max-people N``: one BVH per person (``OUT.p<id>.bvh``), the JSON's people per frame."""
    from model.bvh import write_bvh

    steps = np.diff(np.asarray(src.timestamps, dtype=np.float64))
    fps = round(float(1.0 / np.median(steps)), 2) if len(steps) and np.median(steps) > 0 else 20.0
    people = person_poses(results)
    if not people:
        raise SystemExit("movin infer: no frame had a person in view: nothing to write")
    out = Path(args.out)
    for person, (first, poses) in people.items():
        motion, _ = poses_to_motion(poses, fps=fps)
        path = out.with_name(f"{out.stem}.p{person}{out.suffix}")
        write_bvh(path, motion)
        print(f"infer: person {person}: {motion.n_frames} frames from input frame {src.empty_frames + first} "
              f"-> {path}")
    if args.json:
        Path(args.json).write_text(json.dumps([
            {"frame": src.empty_frames + k, "timestamp": r.timestamp,
             "people": [{"person": p.person, "state": p.state, **_pose_json(p.pose)}
                        for p in r.people if p.pose is not None]}
            for k, r in enumerate(results)
        ]))
    return 0


# ---- the tracker, frame by frame ------------------------------------------------------------


def infer(src: FrameSource, calibration, tracker: LiveTracker) -> list[FrameResult]:
    """The tracker's result for every frame after the empty room, causally, as live."""
    tracker.set_calibration(calibration)
    start = src.empty_frames
    return list(tracker.run(src.frames[start:], src.timestamps[start:]))


def poses_to_motion(poses: list[PoseFrame | None], fps: float = 20.0):
    """Poses from the first frame with a person on; gaps hold the last pose. -> model.bvh.Motion

    ``joint_Root`` stays at the origin and ``Hips`` carries the world position (``model.pose``'s
    "origin" form, as the Bandai files hold it); the rest skeleton is the median of the predicted
    bones, and each frame keeps its own (they change while the body scale settles), so the BVH's
    forward kinematics is the stream's.
    """
    from model.bvh import Motion
    from model.skeleton import bandai_skeleton

    first = next((k for k, p in enumerate(poses) if p is not None), None)
    if first is None:
        raise ValueError("no frame had a person in view: nothing to write")
    kept, last = [], None
    for p in poses[first:]:
        last = p if p is not None else last
        kept.append(last)
    arrays = stack_poses(kept)
    offsets = np.median(arrays["offsets"], axis=0)
    sk = bandai_skeleton().with_offsets(offsets)
    l_trans = local_translations(arrays["root_position"], arrays["rotations"], arrays["offsets"], root="origin")
    return Motion(sk, arrays["rotations"], l_trans, 1.0 / fps), first


def cmd_infer(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="movin infer", description="Run the live tracker on a session, recording or source; write BVH."
    )
    ap.add_argument("input", help="session .npz (movin simulate), recording .mcap or a SOURCE such as ros:BAG "
                    "(docs/sensors.md)")
    ap.add_argument("-o", "--out", required=True,
                    help="output .bvh (the sensor's rate, centimetres, Bandai joint names)")
    ap.add_argument("--calibration", help="calibration JSON (default: from the input's empty frames or its own)")
    ap.add_argument("--empty-frames", type=int, help="the first N frames show the empty room: calibrate from "
                    "them and start after them (default: what the input says, 0 for sensor files)")
    ap.add_argument("--checkpoint", help="model checkpoint (default: the shipped weights)")
    ap.add_argument("--no-ik", action="store_true", help="skip the foot-contact IK")
    ap.add_argument("--no-smoothing", action="store_true", help="skip the One Euro pose filter")
    ap.add_argument("--no-body-scale", action="store_true", help="keep the network's body size (model.bodyscale)")
    ap.add_argument("--z", choices=("mean", "sample"), default="mean")
    ap.add_argument("--lost-after", type=int, default=LOST_AFTER,
                    help="frames without a person before it counts as lost, as the server's lost_after")
    ap.add_argument("--json", help="also write the per-frame poses as JSON here")
    ap.add_argument("--max-people", type=int, default=1, metavar="N",
                    help="track up to N people (default 1: one pose per frame, as before); N > 1: -o OUT.bvh "
                         "writes OUT.p<id>.bvh per person, --json a list of people per frame")
    ap.add_argument("--rate", type=float, default=None, metavar="HZ",
                    help="write the display-rate stream instead (60: the poses a ?rate=60 client gets, "
                    "upsampled causally by tracker.upsample, from the first pose)")
    args = ap.parse_args(argv)
    from model.bvh import write_bvh
    from model.runtime import PoseEstimator

    if not 1 <= args.max_people <= 64:
        raise SystemExit(f"movin infer: --max-people must be in 1..64, got {args.max_people}")
    src = load_source(args.input)
    if args.empty_frames is not None:
        if not 0 <= args.empty_frames < len(src.frames):
            raise SystemExit(f"movin infer: --empty-frames {args.empty_frames} out of 0..{len(src.frames) - 1}")
        src.empty_frames = args.empty_frames
    calibration = source_calibration(src, args.calibration)
    est = PoseEstimator.from_checkpoint(args.checkpoint, z=args.z)
    tracker = build_tracker(est, ik=not args.no_ik, smoothing=not args.no_smoothing, lost_after=args.lost_after,
                            body_scale=not args.no_body_scale, max_people=args.max_people)
    results = infer(src, calibration, tracker)
    if args.max_people > 1:
        if args.rate is not None:
            raise SystemExit("movin infer: --rate is for one person (--max-people 1)")
        return _write_people(args, src, results)
    steps = np.diff(np.asarray(src.timestamps, dtype=np.float64))
    # the sensor's rate, to 0.01 Hz: a device clock's microsecond jitter (or epoch timestamps' float64
    # rounding) must not change the BVH's frame time
    fps = round(float(1.0 / np.median(steps)), 2) if len(steps) and np.median(steps) > 0 else 20.0
    if args.rate is None:
        motion, first = poses_to_motion([r.pose for r in results], fps=fps)
    else:
        from tracker.upsample import RATE_HZ, display_rate_poses

        if args.rate != RATE_HZ:
            raise SystemExit(f"movin infer: --rate must be {RATE_HZ:g} (the display rate), got {args.rate:g}")
        first = next((k for k, r in enumerate(results) if r.pose is not None), None)
        if first is None:
            raise SystemExit("movin infer: no frame had a person in view: nothing to write")
        _, fast = display_rate_poses([(r.timestamp, r.pose) for r in results], rate_hz=args.rate)
        motion, _ = poses_to_motion(fast, fps=args.rate)
    write_bvh(args.out, motion)
    if args.json:
        Path(args.json).write_text(json.dumps([
            None if r.pose is None else {
                "frame": src.empty_frames + k, "timestamp": r.timestamp, "state": r.state,
                "root_position": r.pose.root_position.tolist(), "rotations": r.pose.rotations.tolist(),
                "offsets": r.pose.offsets.tolist(), "contacts": r.pose.contacts.tolist(),
                "positions": r.pose.positions.tolist()}
            for k, r in enumerate(results)
        ]))
    print(f"infer: {motion.n_frames} frames from input frame {src.empty_frames + first} -> {args.out}")
    return 0
