"""`movin bench`: per-stage latency percentiles of the live tracker at batch 1, one core.

It simulates the bundled demo clip once, calibrates from its empty-room frames and runs the same
`tracker.LiveTracker` a live session runs (segmentation, model, smoothing, IK, the lost/found
rule) over the clip, back to back and then paced as a sensor sends frames.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

PERCENTILES = (("p50", 50), ("p90", 90), ("p99", 99))
STAGE_NAMES = {"segment": "calibration_apply", "model": "model", "smooth": "smoothing", "ik": "ik",
               "total": "whole_frame"}
WARM_UP = 20  # frames not timed


def stage_percentiles(results: list) -> tuple[int, dict[str, dict[str, float]]]:
    """(frames with a pose, {stage: {p50, p90, p99, mean}} in ms) over the results that have a pose."""
    stages: dict[str, list[float]] = {}
    for r in results:
        if r.pose is None:
            continue
        for k, v in r.latency_ms.items():
            stages.setdefault(k, []).append(v)
    return len(stages.get("total", [])), {
        STAGE_NAMES.get(k, k): {p: round(float(np.percentile(v, q)), 3) for p, q in PERCENTILES}
        | {"mean": round(float(np.mean(v)), 3)}
        for k, v in stages.items()
    }


def upsample_costs(poses: list, repeats: int = 3) -> dict[str, dict]:
    """Per-frame cost of each upsampler on these (time, pose) frames, as the live stream runs it: a
    frame's push and its corrected step (``frame``), one forecast step (``step``), and the mean per
    60 Hz output step over everything (``per_output_step``), ms."""
    import time

    from tracker.upsample import METHODS, make_upsampler

    out: dict[str, dict] = {}
    for method in METHODS:
        up = make_upsampler(method)
        frame_ms, step_ms, total, n_out = [], [], 0.0, 0
        for _ in range(repeats):
            up.reset()
            for t, pose in poses:
                if pose is None:
                    continue
                t0 = time.perf_counter()
                forecast = list(up.steps_before(t))
                t1 = time.perf_counter()
                up.push(t, pose)
                corrected = up.next()
                t2 = time.perf_counter()
                frame_ms.append((t2 - t1) * 1e3)
                if forecast:
                    step_ms.append((t1 - t0) * 1e3 / len(forecast))
                total += (t2 - t0) * 1e3
                n_out += len(forecast) + (corrected is not None)
        out[method] = {
            "frame": {p: round(float(np.percentile(frame_ms, q)), 3) for p, q in PERCENTILES},
            "step": {p: round(float(np.percentile(step_ms, q)), 3) for p, q in PERCENTILES},
            "per_output_step_mean": round(total / max(n_out, 1), 3), "output_steps": n_out // repeats,
        }
    return out


def cmd_bench(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="movin bench", description="Per-stage latency percentiles at batch 1, one core.")
    ap.add_argument("--checkpoint")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--distance", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=None,
                    help="also time the frames paced at this rate, as a sensor sends them (0: back to back only; "
                         "default: the sensor's, 20 Hz for mlx)")
    ap.add_argument("--json", help="write the JSON here too")
    ap.add_argument("--upsample", action="store_true",
                    help="also time the 60 Hz upsampler (tracker.upsample) on the tracker's poses, every method")
    ap.add_argument("--sensor", default="mlx", metavar="PROFILE",
                    help="simulated sensor profile (formats.profiles; default mlx); --rate defaults to its rate")
    ap.add_argument("--people", type=int, default=1, choices=(1, 2, 3),
                    help="performers in the room (sim.people: the bundled walk, dance and wave clips crossing); "
                         "above 1 the same take with the first performer alone is timed too")
    args = ap.parse_args(argv)
    from formats.profiles import get_profile

    profile = get_profile(args.sensor)
    if args.rate is None:
        args.rate = profile.rate_hz
    import torch  # `movin bench` runs with OMP_NUM_THREADS=1 unless set (server/cli.py)

    torch.set_num_threads(1)
    from calibration.policy import calibrate
    from formats.session_file import SessionFile
    from model.bvh import read_bvh
    from model.runtime import PoseEstimator
    from model.smoothing import SmoothingConfig
    from sim.assets import demo_clip_path
    from sim.session import simulate_session
    from tracker import build_tracker

    if args.people > 1:
        from sim.people import PeopleRig, people_session_arrays

        names = [demo_clip_path(n) for n in ("walk", "dance", "wave")[: args.people]]
        session = SessionFile(people_session_arrays(PeopleRig(names, seed=7, empty_frames=10, profile=profile.name)))
        alone = SessionFile(people_session_arrays(PeopleRig(names, seed=7, empty_frames=10, profile=profile.name,
                                                            only=0))).frames()[10:]
    else:
        motion = read_bvh(demo_clip_path(), fps=profile.rate_hz)
        session = SessionFile(simulate_session(motion, seed=7, empty_frames=10, body="original",
                                               distance=args.distance, profile=profile))
    frames = session.frames()
    calibration = calibrate(frames[:10], profile=profile)
    est = PoseEstimator.from_checkpoint(args.checkpoint, threads=1)
    clip = frames[10:]
    reps = [clip[i % len(clip)] for i in range(args.frames + WARM_UP)]
    stamps = np.arange(len(reps)) / profile.rate_hz  # the sensor's clock, for the model's history

    def timed(rate_hz: float, frames=reps, people: int = args.people) -> tuple[int, int, dict]:
        tracker = build_tracker(est, calibration=calibration,  # a fresh start, as a new session
                                smoothing=SmoothingConfig(rate_hz=profile.rate_hz), max_people=people)
        results = list(tracker.run(frames, stamps, rate_hz=rate_hz))[WARM_UP:]
        n_person, stages = stage_percentiles(results)
        counts.append(float(np.mean([len(r.people) for r in results])))
        return len(results), n_person, stages

    counts: list[float] = []
    n, n_person, stages = timed(0.0)
    if args.upsample:
        tracker = build_tracker(est, calibration=calibration, smoothing=SmoothingConfig(rate_hz=profile.rate_hz))
        poses = [(float(t), r.pose) for t, r in zip(stamps, tracker.run(reps, stamps), strict=True)]
    report = {
        "machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "model_backend": est.backend},
        "frames": n,
        "frames_with_person": n_person,
        "sensor": profile.name,
        "returns_per_frame": round(float(np.mean([len(f) for f in clip])), 1),
        "stages_ms": stages,
    }
    if args.people > 1:
        # the whole frame with everyone against the first performer alone, interleaved runs apart
        _, _, one = timed(0.0, [alone[i % len(alone)] for i in range(args.frames + WARM_UP)], 1)
        report["people"] = {"performers": args.people, "people_per_frame": round(counts[0], 2),
                            "alone_stages_ms": one,
                            "whole_frame_p50_ratio": round(stages["whole_frame"]["p50"] / one["whole_frame"]["p50"], 2)}
    if args.upsample:
        report["upsample_ms"] = upsample_costs(poses[WARM_UP:])
    if args.rate > 0:
        print(f"bench: {n} frames back to back done; now {args.frames + WARM_UP} paced at {args.rate:g} Hz "
              f"({(args.frames + WARM_UP) / args.rate:.0f} s)", file=sys.stderr)
        _, _, paced = timed(args.rate)
        report["paced"] = {"rate_hz": args.rate, "stages_ms": paced}
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0
