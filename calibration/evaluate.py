"""Calibration accuracy over simulated sessions: floor normal, sensor height, foreground P/R.

    python -m calibration.evaluate --sessions 20 [--out out/calibration_eval.json] [--seed 0] [--clutter]
        [--sensor PROFILE] [--background auto|beam|spherical]

Each session is a clip (the simulator's bundled BVH clips, a random window of up to
``--max-frames`` frames) on a random body, in a random furnished room, seen by a randomly mounted
sensor: height 0.5-2.5 m, the performer 2.5-4.5 m away on average, pitch aimed at the body plus
up to ±8°, roll up to ±6°, yaw off the performer by up to ±15°, range noise 1-2 cm, 1 % dropout.
The session starts with ``--empty`` frames of the empty room. The simulator keeps its props out
of the performer's area and out of the sensor's view of it; ``--clutter`` adds a tall box right
beside the performer's area (0-0.3 m past arm's reach), in view and at the performer's range.

Per session, the ground is estimated twice: from the empty frames, and from the first 5 frames
with the performer standing in view (the calibration then used for segmentation); the background
model is fitted on the empty frames. Errors are against the simulator's mount (its
``T_world_sensor`` and ``floor_y``). Foreground precision and recall are counted over the
returns the segmenter examined (all of them, unless a dense frame was thinned:
``calibration.thinning``; ``person_points`` is then the examined returns on the person a frame,
``person_points_all`` all of them) and pooled over the frames
where the performer (the median horizontal range of the true person returns) is 2-5 m away;
person detections in the empty frames are counted separately.

``--sensor`` picks the simulated sensor (``formats.profiles``; default the ML-X), at its own rate:
the window is ``--max-frames`` frames at 20 Hz, as many seconds at the sensor's rate, and range
noise is drawn around the profile's (2/3 to 4/3 of it). ``--background`` picks the background
model: auto (per beam for the ML-X grid, spherical bins for any other pattern), beam or spherical.

Targets: floor normal error <= 0.5°, height error <= 1 cm, precision >= 98 %,
recall >= 95 %.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from calibration.errors import CalibrationError
from calibration.segment import Segmenter
from model.bvh import Motion, read_bvh

TARGETS = {"normal_deg": 0.5, "height_cm": 1.0, "precision": 0.98, "recall": 0.95}
GROUND_FRAMES_WITH_PERSON = 5


def _clips() -> list[Path]:
    import sim

    clips = sorted((Path(sim.__file__).parent / "assets").glob("*.bvh"))
    if not clips:
        raise FileNotFoundError("no BVH clips in sim/assets")
    return clips


def _window(motion: Motion, n: int, rng: np.random.Generator) -> Motion:
    if motion.n_frames <= n:
        return motion
    start = int(rng.integers(0, motion.n_frames - n))
    return Motion(motion.skeleton, motion.l_rotations[start : start + n], motion.l_translations[start : start + n],
                  motion.frame_time)


def _floor_errors(estimate, s_up_true: np.ndarray, height_true: float) -> tuple[float, float]:
    angle = float(np.rad2deg(np.arccos(np.clip(estimate.plane[:3] @ s_up_true, -1.0, 1.0))))
    return angle, float((estimate.height - height_true) * 100.0)


def _cluttered_session(motion: Motion, rng: np.random.Generator, *, seed: int, empty_frames: int, profile=None,
                       **mount) -> dict:
    """A simulated session with a tall box (a cupboard, a plant) standing right beside the performer's
    area, in the sensor's view and at the performer's range: background the person brushes past."""
    from sim.lidar import make_sensor
    from sim.room import Box, Room
    from sim.session import PERFORMER_REACH, Rig, session_arrays

    rig = Rig(motion, seed=seed, empty_frames=empty_frames, body="random", room="random", profile=profile, **mount)
    root_xz = rig.g_positions[:, 1][:, [0, 2]]  # (F, 2) pelvis path
    lo, hi = root_xz.min(axis=0) - PERFORMER_REACH, root_xz.max(axis=0) + PERFORMER_REACH
    centre = (lo + hi) / 2
    sensor_xz = np.array([rig.placement.mount.position[0], rig.placement.mount.position[2]])
    view = (centre - sensor_xz) / np.linalg.norm(centre - sensor_xz)
    side = np.array([-view[1], view[0]]) * rng.choice([-1.0, 1.0])
    size = rng.uniform([0.3, 0.6, 0.3], [0.6, 1.8, 0.6])
    half_area = 0.5 * float(np.abs((hi - lo) @ np.abs(side)))
    gap = float(rng.uniform(0.0, 0.3))
    xz = centre + side * (half_area + gap + 0.5 * max(size[0], size[2]))
    box = Box("clutter", (float(xz[0]), rig.floor_y + size[1] / 2, float(xz[1])), tuple(float(v) for v in size),
              float(rng.uniform(-np.pi, np.pi)))
    rig.room = Room(rig.room.boxes + (box,), rig.room.floor_y, rig.room.props + ("clutter",))
    rig.sensor = make_sensor(rig.profile, rig.placement.mount, rig.room.mesh(), rig.body, rig.noise)
    return session_arrays(rig)


def evaluate_session(
    index: int, *, seed: int = 0, empty: int = 10, max_frames: int = 200, clutter: bool = False,
    profile: str = "mlx", background: str = "auto",
) -> dict:
    from calibration.policy import calibrate, ground_for_profile
    from formats.profiles import get_profile
    from sim.session import simulate_session

    profile = get_profile(profile)

    rng = np.random.default_rng([seed, index])
    clips = _clips()
    clip = clips[index % len(clips)]
    motion = _window(read_bvh(clip).resample(profile.rate_hz), int(round(max_frames * profile.rate_hz / 20.0)), rng)
    mount = {
        "sensor_height": float(rng.uniform(0.5, 2.5)),
        # a depth camera that sees less far (the Kinect's 3.86 m) stands nearer
        "distance": min(float(rng.uniform(2.5, 4.5)), 0.85 * profile.max_range),
        "pitch_offset_deg": float(rng.uniform(-8.0, 8.0)),
        "roll_deg": float(rng.uniform(-6.0, 6.0)),
        "yaw_offset_deg": float(rng.uniform(-15.0, 15.0)),
        "noise_std": float(rng.uniform(2 / 3, 4 / 3)) * profile.range_std,  # 1-2 cm for the ML-X
    }
    sim_seed = int(rng.integers(0, 2**31))
    if clutter:
        session = _cluttered_session(motion, rng, seed=sim_seed, empty_frames=empty, profile=profile, **mount)
    else:
        session = simulate_session(
            motion, seed=sim_seed, empty_frames=empty, body="random", room="random", profile=profile, **mount
        )
    from formats.session_file import SessionFile

    sf = SessionFile(session)
    frames = sf.frames()
    truth_frames = [sf.foreground[sf.frame_slice(i)] for i in range(sf.n_frames)]
    T_true = session["T_world_sensor"]
    s_up_true = T_true[:3, :3].T @ np.array([0.0, 1.0, 0.0])
    height_true = float(T_true[1, 3] - float(session["floor_y"]))

    row = {"session": index, "clip": clip.stem, "frames": len(frames), **mount,
           "pitch_deg": float(json.loads(str(session["mount"]))["mount"]["pitch_deg"]),
           "props": json.loads(str(session["room"]))["props"]}
    # Ground while the performer stands in view: the first frames of the clip that show them.
    with_person = [i for i in range(empty, len(frames)) if truth_frames[i].any()][:GROUND_FRAMES_WITH_PERSON]
    try:
        ground_empty = ground_for_profile(frames[:empty], profile)
        ground_person = ground_for_profile([frames[i] for i in with_person], profile)
    except CalibrationError as e:
        row["error"] = str(e)
        return row
    row["normal_deg_empty"], row["height_cm_empty"] = _floor_errors(ground_empty, s_up_true, height_true)
    row["normal_deg"], row["height_cm"] = _floor_errors(ground_person, s_up_true, height_true)
    row["person_points_in_ground_frames"] = int(sum(truth_frames[i].sum() for i in with_person))

    calibration = calibrate(frames[:empty], profile=profile, kind=background)
    calibration = calibration.with_ground(ground_person)
    segmenter = Segmenter(calibration)
    tp = fp = fn = truth_all = 0
    in_range = found = empty_detections = 0
    times, cpu = [], []
    for i, (frame, fg) in enumerate(zip(frames, truth_frames, strict=True)):
        start, start_cpu = time.perf_counter(), time.thread_time()
        result = segmenter.apply(frame)
        cpu.append(time.thread_time() - start_cpu)
        times.append(time.perf_counter() - start)
        if i < empty:
            empty_detections += int(result.found)
            continue
        if not fg.any():
            continue
        distance = float(np.median(np.hypot(frame[fg, 0], frame[fg, 1])))
        if not 2.0 <= distance <= 5.0:
            continue
        in_range += 1
        found += int(result.found)
        truth_all += int(fg.sum())
        if result.examined is not None:  # a thinned frame: scored over the returns it examined
            fg = fg & result.examined_mask()
        tp += int((result.foreground & fg).sum())
        fp += int((result.foreground & ~fg).sum())
        fn += int((~result.foreground & fg).sum())
    row.update(
        frames_2_5m=in_range, found_2_5m=found, tp=tp, fp=fp, fn=fn,
        precision=tp / max(tp + fp, 1), recall=tp / max(tp + fn, 1),
        person_points=(tp + fn) / max(in_range, 1),  # examined (all of them when not thinned)
        person_points_all=truth_all / max(in_range, 1),
        empty_detections=empty_detections,
        ms_p50=float(np.percentile(times, 50) * 1e3), ms_p99=float(np.percentile(times, 99) * 1e3),
        cpu_ms_p50=float(np.percentile(cpu, 50) * 1e3), cpu_ms_p99=float(np.percentile(cpu, 99) * 1e3),
    )
    return row


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if "error" not in r]
    tp, fp, fn = (sum(r[k] for r in ok) for k in ("tp", "fp", "fn"))
    summary = {
        "sessions": len(rows),
        "failed": len(rows) - len(ok),
        "normal_deg_max": max(r["normal_deg"] for r in ok),
        "normal_deg_mean": float(np.mean([r["normal_deg"] for r in ok])),
        "height_cm_max_abs": max(abs(r["height_cm"]) for r in ok),
        "height_cm_mean_abs": float(np.mean([abs(r["height_cm"]) for r in ok])),
        "normal_deg_empty_max": max(r["normal_deg_empty"] for r in ok),
        "height_cm_empty_max_abs": max(abs(r["height_cm_empty"]) for r in ok),
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "precision_min": min(r["precision"] for r in ok if r["frames_2_5m"]),
        "recall_min": min(r["recall"] for r in ok if r["frames_2_5m"]),
        "frames_2_5m": sum(r["frames_2_5m"] for r in ok),
        "person_points": sum(r["person_points"] * r["frames_2_5m"] for r in ok) / max(
            sum(r["frames_2_5m"] for r in ok), 1),
        "person_points_all": sum(r["person_points_all"] * r["frames_2_5m"] for r in ok) / max(
            sum(r["frames_2_5m"] for r in ok), 1),
        "found_2_5m": sum(r["found_2_5m"] for r in ok),
        "empty_detections": sum(r["empty_detections"] for r in ok),
        "ms_p50_median": float(np.median([r["ms_p50"] for r in ok])),
        "ms_p99_max": max(r["ms_p99"] for r in ok),
        "cpu_ms_p50_median": float(np.median([r["cpu_ms_p50"] for r in ok])),
        "cpu_ms_p99_max": max(r["cpu_ms_p99"] for r in ok),
    }
    summary["pass"] = bool(
        summary["failed"] == 0
        and summary["normal_deg_max"] <= TARGETS["normal_deg"]
        and summary["height_cm_max_abs"] <= TARGETS["height_cm"]
        and summary["normal_deg_empty_max"] <= TARGETS["normal_deg"]
        and summary["height_cm_empty_max_abs"] <= TARGETS["height_cm"]
        and summary["precision"] >= TARGETS["precision"]
        and summary["recall"] >= TARGETS["recall"]
    )
    return summary


def format_table(rows: list[dict], summary: dict) -> str:
    head = (f"{'#':>2} {'clip':<34} {'h m':>5} {'pitch':>6} {'roll':>5} {'n° empty':>8} {'n° pers':>7} "
            f"{'dh cm':>6} {'prec %':>7} {'rec %':>6} {'frames':>6} {'pts':>5} {'ms':>5}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['session']:>2} {r['clip'][:34]:<34} FAILED: {r['error']}")
            continue
        lines.append(
            f"{r['session']:>2} {r['clip'][:34]:<34} {r['sensor_height']:5.2f} {r['pitch_deg']:+6.1f} "
            f"{r['roll_deg']:+5.1f} {r['normal_deg_empty']:8.3f} {r['normal_deg']:7.3f} {r['height_cm']:+6.2f} "
            f"{r['precision'] * 100:7.2f} {r['recall'] * 100:6.2f} {r['frames_2_5m']:>6} "
            f"{r['person_points']:5.0f} {r['ms_p50']:5.2f}"
        )
    s = summary
    lines += [
        "-" * len(head),
        f"floor normal error: max {s['normal_deg_max']:.3f}° (person in view), {s['normal_deg_empty_max']:.3f}° "
        f"(empty room), target <= {TARGETS['normal_deg']}°",
        f"sensor height error: max {s['height_cm_max_abs']:.2f} cm (person in view), "
        f"{s['height_cm_empty_max_abs']:.2f} cm (empty room), target <= {TARGETS['height_cm']} cm",
        f"foreground at 2-5 m: precision {s['precision'] * 100:.2f}% (worst session {s['precision_min'] * 100:.2f}%), "
        f"recall {s['recall'] * 100:.2f}% (worst {s['recall_min'] * 100:.2f}%) over {s['frames_2_5m']} frames, "
        f"person found in {s['found_2_5m']}; targets >= {TARGETS['precision'] * 100:.0f}% / "
        f"{TARGETS['recall'] * 100:.0f}%",
        f"returns on the person a frame at 2-5 m: {s['person_points']:.0f} examined of {s['person_points_all']:.0f}",
        f"false person detections in empty frames: {s['empty_detections']}",
        f"apply, wall clock: {s['ms_p50_median']:.2f} ms/frame (median of session medians), worst session p99 "
        f"{s['ms_p99_max']:.2f} ms; CPU time: {s['cpu_ms_p50_median']:.2f} ms, worst p99 {s['cpu_ms_p99_max']:.2f} ms",
        f"{s['sessions']} sessions, {s['failed']} failed: {'PASS' if s['pass'] else 'FAIL'}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m calibration.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--empty", type=int, default=10, help="empty-room frames at the start of each session")
    parser.add_argument("--max-frames", type=int, default=200, help="clip frames per session (20 Hz)")
    parser.add_argument("--clutter", action="store_true",
                        help="stand a tall box right beside each performer's area (harder for precision)")
    parser.add_argument("--sensor", default="mlx", metavar="PROFILE",
                        help="sensor profile (formats.profiles; default mlx)")
    parser.add_argument("--background", default="auto", choices=("auto", "beam", "spherical"),
                        help="background model (auto: per beam for a grid, spherical bins otherwise)")
    parser.add_argument("--out", default="out/calibration_eval.json", help="JSON report to write (out/ is git-ignored)")
    args = parser.parse_args(argv)
    if args.sessions < 1:
        parser.error(f"--sessions must be >= 1, got {args.sessions}")
    o3d.utility.set_max_threads(1)
    rows = []
    for i in range(args.sessions):
        rows.append(evaluate_session(i, seed=args.seed, empty=args.empty, max_frames=args.max_frames,
                                     clutter=args.clutter, profile=args.sensor, background=args.background))
        print(f"session {i + 1}/{args.sessions} done", file=sys.stderr)
    summary = summarise(rows)
    print(format_table(rows, summary))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"targets": TARGETS, "summary": summary, "sessions": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if summary["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
