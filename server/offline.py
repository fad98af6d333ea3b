"""Offline commands that run the live pipeline: `movin infer`, `movin evaluate`, `movin bench`.

They sit in the command layer (server) because they tie everything together: the simulator
(evaluate, bench), the calibration, the model and the same `server.pipeline.Pipeline` that the
live server runs, frame by frame and causally, so offline results are the live results.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


# ---- inputs ---------------------------------------------------------------------------------


@dataclass
class FrameSource:
    """Frames of a session file or a recording, in the sensor frame."""

    frames: list[np.ndarray]
    timestamps: np.ndarray
    empty_frames: int  # leading frames of the empty room (0 for recordings)
    session: dict | None  # the session file's arrays, when it is one
    calibration: object | None = None  # the recording's own calibration, when it holds one


def load_source(path: str | Path) -> FrameSource:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such session or recording")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as d:
            session = {k: d[k] for k in d.files}
        for key in ("points", "frame_offsets", "timestamps", "empty_frames"):
            if key not in session:
                raise ValueError(f"{path}: not a session file (no {key!r})")
        off = session["frame_offsets"]
        frames = [session["points"][off[i] : off[i + 1]] for i in range(len(off) - 1)]
        return FrameSource(frames, session["timestamps"], int(session["empty_frames"]), session)
    if path.suffix == ".mcap":
        from server.recorder import iter_recording_frames, read_recording

        items = list(iter_recording_frames(path))
        rec = read_recording(path, points=False)
        calibration = None
        doc = getattr(rec, "calibration", None)
        if doc:
            from calibration.store import Calibration

            calibration = Calibration.from_dict(doc) if isinstance(doc, dict) else doc
        return FrameSource([p for _, p in items], np.array([t for t, _ in items]), 0, None, calibration)
    raise ValueError(f"{path}: unknown input type {path.suffix!r} (need a .npz session or a .mcap recording)")


def source_calibration(src: FrameSource, calibration_path: str | Path | None):
    from calibration.store import Calibration
    from model.sensor import SensorSpec

    if calibration_path:
        return Calibration.load(calibration_path)
    if src.calibration is not None:
        return src.calibration
    if src.empty_frames <= 0:
        raise ValueError("the input has no empty-room frames to calibrate from: pass --calibration FILE")
    has_spec = src.session is not None and "sensor" in src.session
    spec = SensorSpec.from_json(str(src.session["sensor"])) if has_spec else None
    from calibration.store import calibrate_empty_room

    return calibrate_empty_room(src.frames[: src.empty_frames], spec)


# ---- the pipeline, frame by frame --------------------------------------------------------


def run_pipeline(frames, calibration, estimator, ik=None, start: int = 0, smoother=None, rate_hz: float = 0.0):
    """[(frame index, PoseFrame | None, latency_ms)] for frames[start:], causally.

    ``rate_hz`` > 0 paces the frames as a sensor does (frame k starts at k / rate_hz, the machine
    idle in between); 0 runs them back to back.
    """
    from server.pipeline import Pipeline

    pipe = Pipeline(estimator, ik, smoother=smoother)
    pipe.set_calibration(calibration)
    out = []
    t_start = time.perf_counter()
    for k, i in enumerate(range(start, len(frames))):
        if rate_hz > 0:
            wait = t_start + k / rate_hz - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        t0 = time.perf_counter()
        res = pipe.process(frames[i])
        lat = dict(res.latency_ms)
        lat["total"] = (time.perf_counter() - t0) * 1e3
        out.append((i, res.pose, lat))
    return out


def poses_to_motion(poses: list, fps: float = 20.0):
    """Poses from the first frame with a person on; gaps hold the last pose. -> model.bvh.Motion"""
    from model.bvh import Motion
    from model.skeleton import bandai_skeleton

    first = next((k for k, p in enumerate(poses) if p is not None), None)
    if first is None:
        raise ValueError("no frame had a person in view: nothing to write")
    kept, last = [], None
    for p in poses[first:]:
        last = p if p is not None else last
        kept.append(last)
    offsets = np.median(np.stack([p.offsets for p in kept]), axis=0)
    sk = bandai_skeleton().with_offsets(offsets)
    l_rot = np.stack([p.rotations for p in kept])
    l_trans = np.broadcast_to(offsets, l_rot.shape[:2] + (3,)).copy()
    l_trans[:, 0] = 0.0
    l_trans[:, 1] = np.stack([p.root_position for p in kept])
    return Motion(sk, l_rot, l_trans, 1.0 / fps), first


def cmd_infer(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="movin infer", description="Run the live pipeline on a session or recording; write BVH."
    )
    ap.add_argument("input", help="session .npz (movin simulate) or recording .mcap")
    ap.add_argument("-o", "--out", required=True, help="output .bvh (20 Hz, centimetres, Bandai joint names)")
    ap.add_argument("--calibration", help="calibration JSON (default: from the input's empty frames or its own)")
    ap.add_argument("--checkpoint", help="model checkpoint (default: the shipped weights)")
    ap.add_argument("--no-ik", action="store_true", help="skip the foot-contact IK")
    ap.add_argument("--no-smoothing", action="store_true", help="skip the One Euro pose filter")
    ap.add_argument("--z", choices=("mean", "sample"), default="mean")
    ap.add_argument("--json", help="also write the per-frame poses as JSON here")
    args = ap.parse_args(argv)
    from model.bvh import write_bvh
    from model.ik import FootContactIK
    from model.runtime import PoseEstimator
    from model.smoothing import PoseSmoother

    src = load_source(args.input)
    calibration = source_calibration(src, args.calibration)
    est = PoseEstimator.from_checkpoint(args.checkpoint, z=args.z)
    ik = None if args.no_ik else FootContactIK(est.skeleton)
    smoother = None if args.no_smoothing else PoseSmoother(est.skeleton)
    results = run_pipeline(src.frames, calibration, est, ik, start=src.empty_frames, smoother=smoother)
    motion, first = poses_to_motion([p for _, p, _ in results])
    write_bvh(args.out, motion)
    if args.json:
        Path(args.json).write_text(json.dumps([
            None if p is None else {"frame": i, "timestamp": float(src.timestamps[i]),
                                    "root_position": p.root_position.tolist(), "rotations": p.rotations.tolist(),
                                    "contacts": p.contacts.tolist()}
            for i, p, _ in results
        ]))
    print(f"infer: {motion.n_frames} frames from input frame {src.empty_frames + first} -> {args.out}")
    return 0


# ---- bench ------------------------------------------------------------------------------


PERCENTILES = (("p50", 50), ("p90", 90), ("p99", 99))


def cmd_bench(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="movin bench", description="Per-stage latency percentiles at batch 1, one core.")
    ap.add_argument("--checkpoint")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--distance", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=20.0,
                    help="also time the frames paced at this rate, as a sensor sends them (0: back to back only)")
    ap.add_argument("--json", help="write the JSON here too")
    args = ap.parse_args(argv)
    import torch  # `movin bench` runs with OMP_NUM_THREADS=1 unless set (server/cli.py)

    torch.set_num_threads(1)
    from calibration.store import calibrate_empty_room
    from model.bvh import read_bvh
    from model.ik import FootContactIK
    from model.runtime import PoseEstimator
    from model.smoothing import PoseSmoother
    from sim.assets import demo_clip_path
    from sim.session import simulate_session

    motion = read_bvh(demo_clip_path(), fps=20)
    session = simulate_session(motion, seed=7, empty_frames=10, body="original", distance=args.distance)
    off = session["frame_offsets"]
    frames = [session["points"][off[i] : off[i + 1]] for i in range(len(off) - 1)]
    calibration = calibrate_empty_room(frames[:10])
    est = PoseEstimator.from_checkpoint(args.checkpoint, threads=1)
    ik = FootContactIK(est.skeleton)
    clip = frames[10:]
    reps = [clip[i % len(clip)] for i in range(args.frames + 20)]
    name = {"segment": "calibration_apply", "model": "model", "smooth": "smoothing", "ik": "ik", "total": "whole_frame"}

    def timed(rate_hz: float) -> tuple[int, int, dict]:
        results = run_pipeline(reps, calibration, est, ik, smoother=PoseSmoother(est.skeleton),
                               rate_hz=rate_hz)[20:]  # skip warm-up
        stages: dict[str, list[float]] = {}
        for _, pose, lat in results:
            if pose is None:
                continue
            for k, v in lat.items():
                stages.setdefault(k, []).append(v)
        return len(results), len(stages.get("total", [])), {
            name.get(k, k): {p: round(float(np.percentile(v, q)), 3) for p, q in PERCENTILES}
            | {"mean": round(float(np.mean(v)), 3)}
            for k, v in stages.items()
        }

    n, n_person, stages = timed(0.0)
    report = {
        "machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "model_backend": est.backend},
        "frames": n,
        "frames_with_person": n_person,
        "stages_ms": stages,
    }
    if args.rate > 0:
        print(f"bench: {n} frames back to back done; now {args.frames + 20} paced at {args.rate:g} Hz "
              f"({(args.frames + 20) / args.rate:.0f} s)", file=sys.stderr)
        _, _, paced = timed(args.rate)
        report["paced"] = {"rate_hz": args.rate, "stages_ms": paced}
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0


# ---- evaluate ---------------------------------------------------------------------------


def _split_clips(motion_dir: Path, split: str = "clip", side: str = "test") -> list[Path]:
    from evaluation.dataset import find_clips
    from model.splits import evaluation_clips

    return evaluation_clips(find_clips(motion_dir, REPO / "data"), split, side)


def _estimate_live(pipe, segs: list) -> list:
    """Poses of the segmented frames as a live session makes them: coasting through a short
    dropout of the person, lost and reset at `Settings.lost_after` misses (`server.pipeline.Dropout`,
    the session's own rule)."""
    from server.pipeline import Dropout
    from server.settings import Settings

    dropout, tracking, poses = Dropout(Settings().lost_after), True, []
    for seg in segs:
        poses.append(pipe.estimate(seg, coast=tracking))
        if dropout.update(seg.found, tracking=tracking):
            tracking = False
            pipe.reset()
        elif seg.found:
            tracking = True
    return poses


def evaluate_clip(clip: Path, estimators: dict, *, seed: int, max_frames: int = 0, body: str = "original") -> dict:
    """Simulate one clip, run every estimator through the pipeline -> {row: (pred, gt)}."""
    from calibration.segment import Segmenter
    from calibration.store import calibrate_empty_room
    from model.bvh import read_bvh
    from model.ik import FootContactIK
    from model.kinematics import forward_kinematics
    from model.rotations import quat_from_matrix, quat_mul
    from model.skeleton import bandai_skeleton
    from model.smoothing import PoseSmoother
    from server.pipeline import Pipeline
    from sim.session import simulate_session

    motion = read_bvh(clip, fps=20)
    if max_frames:
        motion = motion.slice(0, max_frames)
    session = simulate_session(motion, seed=seed, empty_frames=10, body=body)
    off = session["frame_offsets"]
    frames = [session["points"][off[i] : off[i + 1]] for i in range(len(off) - 1)]
    n_empty = int(session["empty_frames"])
    calibration = calibrate_empty_room(frames[:n_empty])
    T_clip_cal = session["T_world_sensor"] @ np.linalg.inv(calibration.T_world_sensor)
    R, t = T_clip_cal[:3, :3], T_clip_cal[:3, 3]
    q_R = quat_from_matrix(R)
    gt = {
        "positions": session["gt_joint_positions"][n_empty:],
        "rotations": session["gt_rotations"][n_empty:],
        "root": session["gt_root_positions"][n_empty:],
        "contacts": session["gt_contacts"][n_empty:],
        "offsets": session["gt_offsets"],
    }
    out = {}
    sk = bandai_skeleton()
    # Segmentation does not depend on the estimator: run it once and give every row the same
    # segmented frames, through the live Pipeline's estimate stage (model, smoothing, IK).
    segmenter = Segmenter(calibration)
    segs = [segmenter.apply(f) for f in frames[n_empty:]]
    for row, (est, use_ik, *smoothing) in estimators.items():
        ik = FootContactIK(sk) if use_ik else None
        smoother = PoseSmoother(sk, smoothing[0]) if smoothing and smoothing[0] is not None else None
        pipe = Pipeline(est, ik, smoother=smoother)  # a new pipeline resets the estimator first
        poses = _estimate_live(pipe, segs)
        F = len(poses)
        pos = np.full((F, sk.n_joints, 3), np.nan)
        rot = np.tile(np.array([0.0, 0, 0, 1]), (F, sk.n_joints, 1))
        root = np.full((F, 3), np.nan)
        contacts = np.zeros((F, 2))
        offsets = np.zeros((F, sk.n_joints, 3))
        last = None
        for k, p in enumerate(poses):
            last = p if p is not None else last
            if last is None:
                continue
            rots = last.rotations.copy()
            rots[1] = quat_mul(q_R, rots[1])  # calibrated world -> clip world
            root_w = R @ last.root_position + t
            l_trans = last.offsets.copy()
            l_trans[0] = 0.0
            l_trans[1] = root_w
            pos[k] = forward_kinematics(sk.parents, l_trans, rots)[0]
            rot[k], root[k], contacts[k], offsets[k] = rots, root_w, last.contacts, last.offsets
        out[row] = {"positions": pos, "rotations": rot, "root": root, "contacts": contacts, "offsets": offsets}
    return {"pred": out, "gt": gt}


def cmd_evaluate(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="movin evaluate", description="Simulate -> infer -> the paper's metrics.")
    ap.add_argument("--bvh", nargs="*", help="clips to evaluate (default: --split's side of the shared data)")
    ap.add_argument("--split", choices=("clip", "style", "content"), default="clip",
                    help="held-out clips, whole held-out styles, or whole held-out kinds of motion (model.splits)")
    ap.add_argument("--side", choices=("val", "test"), default="test",
                    help="choose checkpoints and settings on val; report test once")
    ap.add_argument("--body", choices=("auto", "original", "random"), default="auto",
                    help="performer's body: auto is the clip's own for --split clip, random bodies otherwise")
    ap.add_argument("--motion", type=Path, default=REPO.parent / "shared" / "motion" / "bandai-namco")
    ap.add_argument("--checkpoint", help="the model (default: shipped weights)")
    ap.add_argument("--ablation", action="append", default=[], metavar="NAME=CKPT",
                    help="extra rows, e.g. 'without past point clouds=runs/nohist/checkpoint.pt'")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--no-smoothing", action="store_true", help="score the raw poses (no One Euro filter) in every row")
    ap.add_argument("--max-clips", type=int, default=0, help="at most N clips, evenly spaced over the split's sorted list")
    ap.add_argument("--max-frames", type=int, default=0, help="evaluate only the first N frames of each clip")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--json", help="write the metrics as JSON here")
    ap.add_argument("--plot", help="per-joint error plot (PNG)")
    args = ap.parse_args(argv)
    from model.metrics import MetricAccumulator, format_table, plot_per_joint
    from model.runtime import PoseEstimator

    clips = [Path(p) for p in args.bvh] if args.bvh else _split_clips(args.motion, args.split, args.side)
    body = args.body if args.body != "auto" else "original" if args.bvh or args.split == "clip" else "random"
    if args.max_clips and len(clips) > args.max_clips:  # evenly spaced over the sorted list: every content and style
        clips = [clips[i] for i in np.linspace(0, len(clips) - 1, args.max_clips).round().astype(int)]
    if not clips:
        print("evaluate: no clips", file=sys.stderr)
        return 2
    from model.smoothing import SmoothingConfig

    smooth = None if args.no_smoothing else SmoothingConfig()
    main = PoseEstimator.from_checkpoint(args.checkpoint)
    estimators = {"MOVIN (ours)": (main, True, smooth), "MOVIN (ours), no IK": (main, False, smooth)}
    if smooth is not None:
        estimators["MOVIN (ours), no IK, no smoothing"] = (main, False, None)
    for item in args.ablation:
        name, _, ck = item.partition("=")
        estimators[name] = (PoseEstimator.from_checkpoint(ck), True, smooth)
    if not args.no_baseline:
        from model.baseline import PointFitBaseline

        estimators["non-learned baseline"] = (PointFitBaseline(), False, smooth)
    from tqdm import tqdm

    accs = {row: MetricAccumulator() for row in estimators}
    missing = dict.fromkeys(estimators, 0)
    total = 0
    for ci, clip in enumerate(tqdm(clips, desc="evaluate", unit="clip")):
        res = evaluate_clip(clip, estimators, seed=args.seed + ci, max_frames=args.max_frames, body=body)
        total += len(res["gt"]["root"])
        for row, pred in res["pred"].items():
            # Frames before the first detection have no pose: they are counted, not scored.
            valid = np.isfinite(pred["root"]).all(axis=1)
            missing[row] += int((~valid).sum())
            accs[row].add(pred, {**res["gt"], "valid": valid})
    rows = {row: acc.result() | {"frames_without_pose": missing[row], "frames_total": total}
            for row, acc in accs.items()}
    print(format_table(rows))
    for row in rows:
        print(f"{row}: {missing[row]} of {total} frames had no pose yet (not scored)")
    if args.json:
        doc = {"split": None if args.bvh else args.split, "side": None if args.bvh else args.side, "body": body,
               "clips": [c.name for c in clips], "rows": rows}
        Path(args.json).write_text(json.dumps(doc, indent=1, default=float))
    if args.plot:
        plot_per_joint(rows, args.plot)
    return 0
