"""`movin evaluate`: simulate the test clips, run the live tracker on them, score the paper's metrics.

Each clip is simulated once (`sim.session.simulate_session`), calibrated from its empty-room frames
and segmented once; every row (the model with and without IK and smoothing, ablations, the
non-learned baseline) then runs the segmented frames through its own `tracker.LiveTracker`, with the
live session's rule for losing and finding the person (`LiveTracker.track`), so the scores are
those of the poses a live session makes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _split_clips(motion_dir: Path, split: str = "clip", side: str = "test") -> list[Path]:
    from evaluation.dataset import find_clips
    from model.splits import evaluation_clips

    return evaluation_clips(find_clips(motion_dir, REPO / "data"), split, side)


def prepare_clip(clip, *, seed: int, max_frames: int = 0, body: str = "original", profile=None) -> dict:
    """Simulate one clip (a BVH path, or a `model.bvh.Motion` at the profile's rate), calibrate
    from its empty-room frames and segment it once -> what every row's tracker runs on:
    {"segs", "stamps", "gt", "R", "t", "rate_hz"} (R, t: calibrated world -> clip world).

    body: the performer ("original": the clip's own; "random": capsules drawn from the seed; "mesh",
    "mesh-test": a skinned body of the training draw or of the held-out phenotypes, from the seed).
    profile: the simulated sensor (`formats.profiles`; default mlx), at its own rate: the clip is
    resampled to it, and `max_frames` counts 20 Hz frames (the same seconds at any rate).
    """
    from calibration.policy import calibrate
    from calibration.segment import Segmenter
    from formats.profiles import get_profile
    from formats.session_file import SessionFile
    from model.bvh import read_bvh
    from sim.session import simulate_session

    profile = get_profile(profile)
    motion = clip if not isinstance(clip, str | Path) else read_bvh(clip, fps=profile.rate_hz)
    if max_frames:
        motion = motion.slice(0, int(round(max_frames * profile.rate_hz / 20.0)))
    session = SessionFile(simulate_session(motion, seed=seed, empty_frames=10, body=body, profile=profile))
    frames = session.frames()
    n_empty = session.empty_frames
    calibration = calibrate(frames[:n_empty], profile=profile)
    T_clip_cal = session.T_world_sensor @ np.linalg.inv(calibration.T_world_sensor)
    gt = {
        "positions": session["gt_joint_positions"][n_empty:],
        "rotations": session["gt_rotations"][n_empty:],
        "root": session["gt_root_positions"][n_empty:],
        "contacts": session["gt_contacts"][n_empty:],
        "offsets": session["gt_offsets"],
    }
    # Segmentation does not depend on the estimator: run it once and give every row the same
    # segmented frames, through its own tracker's stages after segmentation (model, smoothing, IK).
    segmenter = Segmenter(calibration)
    segs = [segmenter.apply(f) for f in frames[n_empty:]]
    return {"segs": segs, "stamps": session.timestamps[n_empty:], "gt": gt, "R": T_clip_cal[:3, :3],
            "t": T_clip_cal[:3, 3], "rate_hz": profile.rate_hz, "body": str(session["body"]),
            "floor_y": float(session["floor_y"]), "seed": seed}


def run_rows(prepared: dict, estimators: dict) -> dict:
    """Every estimator's row over one prepared clip, through its own `tracker.LiveTracker` (the live
    session's lost/found rule) -> {"pred": {row: arrays}, "gt": arrays}.

    ``estimators``: {row: (estimator, use_ik, smoothing config or None[, body scale[, calibration]])}
    (calibration: `performer_lengths`' method).
    """
    from model.kinematics import forward_kinematics
    from model.pose import local_translations
    from model.rotations import quat_from_matrix, quat_mul
    from model.skeleton import bandai_skeleton
    from tracker import build_tracker

    R, t = prepared["R"], prepared["t"]
    q_R = quat_from_matrix(R)
    segs, stamps = prepared["segs"], prepared["stamps"]
    out = {}
    sk = bandai_skeleton()
    for row, (est, use_ik, *rest) in estimators.items():
        config = rest[0] if rest else None
        config = None if config is None else dataclasses.replace(config, rate_hz=prepared["rate_hz"])
        scale = rest[1] if len(rest) > 1 else True
        calibrate = rest[2] if len(rest) > 2 else None
        tracker = build_tracker(est, ik=use_ik, smoothing=config if config is not None else False, body_scale=scale)
        if calibrate:
            tracker.body_scale.calibrate(performer_lengths(calibrate, {"body": prepared["body"]}, segs,
                                                           prepared["seed"]))
        # a new tracker resets the estimator first
        poses = [tracker.track(seg, timestamp=float(ts)) for seg, ts in zip(segs, stamps, strict=True)]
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
            l_trans = local_translations(root_w, rots, last.offsets, root="origin")
            pos[k] = forward_kinematics(sk.parents, l_trans, rots)[0]
            rot[k], root[k], contacts[k], offsets[k] = rots, root_w, last.contacts, last.offsets
        out[row] = {"positions": pos, "rotations": rot, "root": root, "contacts": contacts, "offsets": offsets,
                    "has_pose": np.array([p is not None for p in poses])}  # False: held from an earlier frame
    # the session's clock, body and floor: what the 60 Hz ground truth needs (evaluation.upsample)
    return {"pred": out, "gt": prepared["gt"], "timestamps": np.asarray(stamps, dtype=np.float64),
            "body": prepared.get("body", ""), "floor_y": prepared.get("floor_y", float("nan")),
            "rate_hz": prepared["rate_hz"]}


def evaluate_clip(clip: Path, estimators: dict, *, seed: int, max_frames: int = 0, body: str = "original",
                  profile=None) -> dict:
    """Simulate one clip (`prepare_clip`), run every estimator through the live tracker (`run_rows`)
    -> {"pred": {row: arrays}, "gt": arrays, "timestamps", "body", "floor_y", "rate_hz"}."""
    return run_rows(prepare_clip(clip, seed=seed, max_frames=max_frames, body=body, profile=profile), estimators)


def _evaluate_people(args) -> int:
    """``movin evaluate --people N``: one take of N performers (``evaluation.people``)."""
    from evaluation.people import evaluate_people, format_people
    from model.runtime import PoseEstimator
    from tracker import build_tracker

    clips = [Path(p) for p in args.bvh] if args.bvh else _split_clips(args.motion, args.split, args.side)
    if len(clips) < args.people:
        print(f"evaluate: --people {args.people} needs {args.people} clips, got {len(clips)}", file=sys.stderr)
        return 2
    body = resolve_body(args.body, args.split, bool(args.bvh))
    est = PoseEstimator.from_checkpoint(args.checkpoint)

    def factory(calibration, max_people):
        from model.smoothing import SmoothingConfig

        smoothing = False if args.no_smoothing else SmoothingConfig(rate_hz=get_rate(args.sensor))
        return build_tracker(est, smoothing=smoothing, calibration=calibration, max_people=max_people)

    takes: list = list(clips[: args.people])
    if args.max_frames:
        from model.bvh import read_bvh

        rate = get_rate(args.sensor)
        takes = [read_bvh(c, fps=rate).slice(0, int(round(args.max_frames * rate / 20.0))) for c in takes]
    result = evaluate_people(takes, factory, layout=args.layout, seed=args.seed, profile=args.sensor, body=body)
    print(format_people(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def get_rate(profile: str) -> float:
    from formats.profiles import get_profile

    return get_profile(profile).rate_hz


def performer_lengths(method: str, session, segs, seed: int) -> np.ndarray:
    """Calibrated bone lengths (J,) of the session's performer: "apose" fits the body model to an
    A-pose frame of the same (mesh) body (`sim.performer_fit`); "first-second" reads the stature
    from the first 20 segmented frames' highest returns and takes the average build's skeleton."""
    from sim.performer_fit import fit_apose, simulate_apose, stature_from_tops, stature_skeleton

    if method == "first-second":
        tops = [float(s.sampled[s.valid, 1].max()) for s in segs[:20] if s.valid.sum() >= 30]
        if not tops:
            raise ValueError("first-second calibration: no frame with 30 points on the performer")
        return np.linalg.norm(stature_skeleton(stature_from_tops(tops)).offsets, axis=1)
    if method == "apose":
        from sim.mesh_body import Phenotype, build_mesh_body

        body = json.loads(str(session["body"]))
        if body.get("kind") != "mesh":
            raise ValueError("an A-pose calibration needs a mesh body (--body mesh)")
        mesh = build_mesh_body(Phenotype.from_dict(body))
        pts, sensor = simulate_apose(mesh, np.random.default_rng(seed))
        return np.linalg.norm(fit_apose(pts, sensor, seed=seed).skeleton.offsets, axis=1)
    raise ValueError(f"unknown calibration {method!r}")


def resolve_body(body: str, split: str, own_clips: bool = False) -> str:
    """`--body` -> the `simulate_session` body: auto/capsule and mesh pick per split (see --help)."""
    if body in ("auto", "capsule"):
        return "original" if own_clips or split == "clip" else "random"
    if body == "mesh":
        return "mesh" if own_clips or split == "clip" else "mesh-test"
    return body


def cmd_evaluate(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="movin evaluate", description="Simulate -> infer -> the paper's metrics.")
    ap.add_argument("--bvh", nargs="*", help="clips to evaluate (default: --split's side of the shared data)")
    ap.add_argument("--split", choices=("clip", "style", "content"), default="clip",
                    help="held-out clips, whole held-out styles, or whole held-out kinds of motion (model.splits)")
    ap.add_argument("--side", choices=("val", "test"), default="test",
                    help="choose checkpoints and settings on val; report test once")
    ap.add_argument("--body", choices=("auto", "capsule", "mesh", "original", "random", "mesh-test"), default="auto",
                    help="performer's body: auto or capsule: capsules, the clip's own for --split clip, random "
                         "ones otherwise; mesh: skinned Anny bodies, the held-out phenotypes (mesh-test) for "
                         "--split style and content, the training draw for --split clip; original, random, "
                         "mesh-test: that body for every split")
    ap.add_argument("--motion", type=Path, default=REPO.parent / "shared" / "motion" / "bandai-namco")
    ap.add_argument("--checkpoint", help="the model (default: shipped weights)")
    ap.add_argument("--ablation", action="append", default=[], metavar="NAME=CKPT",
                    help="extra rows, e.g. 'without past point clouds=runs/nohist/checkpoint.pt'")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--zero-previous", action="store_true",
                    help="add a row conditioned on the mean pose every frame (no IK, no smoothing): "
                         "does the model read the points?")
    ap.add_argument("--no-smoothing", action="store_true", help="score the raw poses (no One Euro filter) in every row")
    ap.add_argument("--max-clips", type=int, default=0, help="at most N clips, evenly spaced over the split's list")
    ap.add_argument("--max-frames", type=int, default=0, help="evaluate only the first N frames of each clip")
    ap.add_argument("--take", type=float, default=0.0, metavar="SECONDS",
                    help="join the clips into takes of at least SECONDS, each through one tracker, and report "
                         "the error against time into the take (evaluation.take)")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--calibrate", action="append", default=[], choices=("first-second", "apose"),
                    help="extra rows with the performer's bone lengths calibrated (sim.performer_fit): from the "
                         "take's first second, or from an A-pose fit (mesh bodies); repeatable")
    ap.add_argument("--json", help="write the metrics as JSON here")
    ap.add_argument("--plot", help="per-joint error plot (PNG)")
    ap.add_argument("--sensor", default="mlx", metavar="PROFILE",
                    help="simulated sensor profile (formats.profiles; default mlx), at its own rate")
    ap.add_argument("--people", type=int, choices=(2, 3), default=None,
                    help="several performers at once (sim.people): the first 2 or 3 clips (--bvh, else the "
                         "split's) on --layout, tracked together and each alone; per-person MJPE, identity "
                         "switches, missed frames, false people (evaluation.people)")
    ap.add_argument("--layout", default="cross", choices=("cross", "behind", "meet"),
                    help="with --people: the performers' paths (sim.people; default cross)")
    args = ap.parse_args(argv)
    from formats.profiles import get_profile

    profile = get_profile(args.sensor)
    if args.people:
        return _evaluate_people(args)
    from model.metrics import MetricAccumulator, format_table, plot_per_joint
    from model.runtime import PoseEstimator

    clips = [Path(p) for p in args.bvh] if args.bvh else _split_clips(args.motion, args.split, args.side)
    body = resolve_body(args.body, args.split, bool(args.bvh))
    if args.max_clips and len(clips) > args.max_clips and not args.take:  # evenly spaced: every content and style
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
    estimators["MOVIN (ours), no body scale"] = (main, True, smooth, False)
    if args.zero_previous:
        estimators["MOVIN (ours), previous pose zeroed, no IK, no smoothing"] = (
            PoseEstimator.from_checkpoint(args.checkpoint, previous="zero"), False, None)
    for method in args.calibrate:
        estimators[f"MOVIN (ours), calibrated ({method})"] = (main, True, smooth, True, method)
    for item in args.ablation:
        name, _, ck = item.partition("=")
        estimators[name] = (PoseEstimator.from_checkpoint(ck), True, smooth)
    if not args.no_baseline:
        from model.baseline import PointFitBaseline

        # the baseline sizes its own skeleton from the cloud: no body scale on top
        estimators["non-learned baseline"] = (PointFitBaseline(fps=profile.rate_hz), False, smooth, False)
    from tqdm import tqdm

    if args.take > 0:
        return _evaluate_takes(args, clips, estimators, body, profile)
    accs = {row: MetricAccumulator(fps=profile.rate_hz) for row in estimators}
    missing = dict.fromkeys(estimators, 0)
    total = 0
    for ci, clip in enumerate(tqdm(clips, desc="evaluate", unit="clip")):
        res = evaluate_clip(clip, estimators, seed=args.seed + ci, max_frames=args.max_frames, body=body,
                            profile=profile)
        total += len(res["gt"]["root"])
        for row, pred in res["pred"].items():
            # Frames before the first detection have no pose: they are counted, not scored.
            valid = np.isfinite(pred["root"]).all(axis=1)
            missing[row] += int((~valid).sum())
            accs[row].add(pred, {**res["gt"], "valid": valid})
    rows = {row: acc.result() | {"frames_without_pose": missing[row], "frames_total": total}
            for row, acc in accs.items()}
    print(format_table(rows))
    from model.metrics import group_errors

    for row, r in rows.items():
        groups = group_errors(r)
        r["groups_cm"] = groups
        print(f"{row}: per group MJPE " + ", ".join(f"{g} {v:.2f} cm" for g, v in groups.items()))
    for row in rows:
        print(f"{row}: {missing[row]} of {total} frames had no pose yet (not scored)")
    if args.json:
        doc = {"split": None if args.bvh else args.split, "side": None if args.bvh else args.side, "body": body,
               "sensor": profile.name, "clips": [c.name for c in clips], "rows": rows}
        Path(args.json).write_text(json.dumps(doc, indent=1, default=float))
    if args.plot:
        plot_per_joint(rows, args.plot)
    return 0


def _evaluate_takes(args, clips: list[Path], estimators: dict, body: str, profile) -> int:
    """`--take`: the clips joined into long takes, each row through one tracker per take."""
    from evaluation.take import concat_take, error_over_time, plot_takes, takes_of
    from model.metrics import MetricAccumulator, format_table

    groups = takes_of(clips, args.take, fps=profile.rate_hz, limit=args.max_clips)
    if not groups:
        print(f"evaluate: the clips make no take of {args.take:.0f} s", file=sys.stderr)
        return 2
    accs = {row: MetricAccumulator(fps=profile.rate_hz) for row in estimators}
    over_time: dict[str, list[dict]] = {row: [] for row in estimators}
    for ti, group in enumerate(groups):
        take = concat_take(group, fps=profile.rate_hz)
        prepared = prepare_clip(take, seed=args.seed + ti, body=body, profile=profile)
        res = run_rows(prepared, estimators)
        for row, pred in res["pred"].items():
            valid = np.isfinite(pred["root"]).all(axis=1)
            accs[row].add(pred, {**res["gt"], "valid": valid})
            r = error_over_time(pred, res["gt"], fps=profile.rate_hz)
            r["clips"] = [c.name for c in group]
            over_time[row].append(r)
            print(f"take {ti + 1} ({r['seconds']:.0f} s, {len(group)} clips) {row}: MJPE {r['take_cm']:.2f} cm, "
                  f"first 20 s {r['first_cm']:.2f}, last 20 s {r['last_cm']:.2f} "
                  f"({r['last_cm'] / r['first_cm']:.2f}x), worst 5 s window {r['worst_ratio']:.2f}x the take")
    rows = {row: acc.result() for row, acc in accs.items()}
    print(format_table(rows))
    if args.json:
        doc = {"split": args.split, "side": args.side, "body": body, "sensor": profile.name, "take_s": args.take,
               "rows": rows, "over_time": over_time}
        Path(args.json).write_text(json.dumps(doc, indent=1, default=float))
    if args.plot:
        plot_takes(over_time, args.plot)
    return 0
