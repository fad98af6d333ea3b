"""Latency of applying a calibration to one frame (the per-frame cost of ``Segmenter.apply``).

``bench_apply`` times transform + background subtraction + floor removal + clustering + person
choice + outlier removal + sampling to 256 on one thread (Open3D's TBB pool limited to one thread
for the run and restored afterwards; the rest is single-threaded numpy). By default the frames are
a synthetic room (``calibration.synthetic``) with a person walking from 2 to 5 m and back, so it runs
anywhere with no dataset; pass a session and its calibration to time real frames.

    python -m calibration.bench            # prints the percentiles
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import open3d as o3d

from calibration import synthetic
from calibration.background import BeamBackground
from calibration.errors import CalibrationError
from calibration.ground import estimate_ground
from calibration.segment import Segmenter
from calibration.store import Calibration
from model.sensor import SensorSpec


def synthetic_scene(n_frames: int, *, seed: int = 0):
    """(calibration, frames list of (N, 3), foreground list of (N,)) of a furnished room."""
    rng = np.random.default_rng(seed)
    spec = SensorSpec()
    room = synthetic.Room(
        furniture=(synthetic.Box((1.2, 0.0, 2.6), (2.4, 0.75, 3.6)), synthetic.Box((-3.5, 0.0, 3.0), (-2.6, 1.9, 3.6))),
        props=(synthetic.Ellipsoid((-1.8, 0.9, 5.5), (0.2, 0.9, 0.2)),),
    )
    T = synthetic.sensor_transform(1.3, np.deg2rad(-6.0), np.deg2rad(1.5))
    empty = [synthetic.render(spec, T, room, rng=rng)[0] for _ in range(10)]
    calibration = (
        Calibration(sensor=spec)
        .with_ground(estimate_ground(empty))
        .with_background(BeamBackground(spec).fit(empty))
    )
    frames, truth = [], []
    for i in range(n_frames):
        phase = 2 * np.pi * i / 120
        z = 3.5 - 1.5 * np.cos(phase)  # 2 m .. 5 m
        body = synthetic.person(0.6 * np.sin(phase), z, phase=i * 0.4, arms_out=0.5 + 0.5 * np.sin(i / 7))
        points, foreground = synthetic.render(spec, T, room, [body], rng=rng)
        frames.append(points)
        truth.append(foreground)
    return calibration, frames, truth


def session_scene(path: str):
    """(calibration fitted on the session's empty frames, the other frames)."""
    from calibration.cli import Session
    from calibration.policy import calibrate_session

    session = Session(path)
    if session.empty_frames == 0:
        raise CalibrationError(f"session {path!r} has no empty frames to calibrate on")
    calibration = calibrate_session([session.frame(i) for i in range(session.empty_frames)], session.file)
    return calibration, [session.frame(i) for i in range(session.empty_frames, session.n_frames)]


def bench_apply(
    n_frames: int = 300,
    *,
    warmup: int = 20,
    frames: list | None = None,
    calibration: Calibration | None = None,
    session: str | None = None,
    threads: int = 1,
    seed: int = 0,
) -> dict:
    """Per-frame latency of ``Segmenter.apply`` in milliseconds.

    Returns {"p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms" (wall clock), "cpu_p50_ms",
    "cpu_p99_ms" (this thread's CPU time: the cost without the preemption a busy machine adds to the
    wall-clock tail), "n_frames", "points_per_frame", "person_points", "threads"}.
    ``frames`` (list of (N, 3) sensor-frame returns) and ``calibration`` default to the synthetic
    scene; ``session`` (a session .npz with empty frames)
    times its frames with a calibration fitted on its empty frames.
    """
    if session is not None:
        calibration, frames = session_scene(session)
    elif frames is None or calibration is None:
        calibration, frames, _ = synthetic_scene(n_frames, seed=seed)
    frames = list(frames)[:n_frames] if n_frames else list(frames)
    segmenter = Segmenter(calibration)
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(threads)
    try:
        for points in frames[:warmup]:
            segmenter.apply(points)
        segmenter.reset()
        times, cpu, person = [], [], []
        for points in frames:
            start, start_cpu = time.perf_counter(), time.thread_time()
            result = segmenter.apply(points)
            cpu.append(time.thread_time() - start_cpu)
            times.append(time.perf_counter() - start)
            person.append(int(result.foreground.sum()))
    finally:
        o3d.utility.set_max_threads(previous)
    ms, cpu_ms = np.asarray(times) * 1e3, np.asarray(cpu) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
        "cpu_p50_ms": float(np.percentile(cpu_ms, 50)),
        "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
        "n_frames": len(frames),
        "points_per_frame": float(np.mean([len(f) for f in frames])),
        "person_points": float(np.mean(person)),
        "threads": threads,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m calibration.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--session", help="time this session's frames instead of the synthetic room")
    args = parser.parse_args(argv)
    print(json.dumps(bench_apply(args.frames, threads=args.threads, session=args.session), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
