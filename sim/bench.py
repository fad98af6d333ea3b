"""How long one simulated frame takes, single-threaded: `python -m sim.bench`.

A frame is everything `simulate_session` does per frame: pose the body mesh, cast the beams that
may hit it, keep the nearer of body and (pre-cast) room, drop returns, add range noise, build the
points. Set-up (reading the clip, FK, building the body, casting the room once) is timed apart.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import open3d as o3d

from sim.assets import demo_clip_path
from sim.session import Rig


def bench_frame(
    n: int = 200,
    *,
    clip=None,
    distance: float = 3.0,
    body: str = "random",
    method: str = "instanced",
    seed: int = 0,
    warmup: int = 10,
    profile: str | None = None,
) -> dict:
    """Median, 99th percentile and mean ms per simulated frame over n frames, on one thread.

    `*_ms` are wall-clock; `cpu_*_ms` the thread's CPU time, which a busy shared machine does
    not inflate (time the thread spent waiting for a core is not counted)."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        t0 = time.perf_counter()
        rig = Rig(clip or demo_clip_path(), seed=seed, distance=distance, body=body, method=method, profile=profile)
        setup_ms = (time.perf_counter() - t0) * 1000
        rng = np.random.default_rng(seed)
        F = rig.n_clip_frames
        for k in range(warmup):
            rig.scan_clip_frame(k % F, rng)
        times, cpu, points, fg = [], [], [], []
        for k in range(n):
            t, c = time.perf_counter(), time.thread_time()
            scan = rig.scan_clip_frame(k % F, rng)
            times.append(time.perf_counter() - t)
            cpu.append(time.thread_time() - c)
            points.append(len(scan.points))
            fg.append(int(scan.foreground.sum()))
    finally:
        o3d.utility.set_max_threads(previous)
    ms = np.asarray(times) * 1000
    cpu_ms = np.asarray(cpu) * 1000
    return {
        "n": n,
        "median_ms": round(float(np.median(ms)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "mean_ms": round(float(ms.mean()), 3),
        "cpu_median_ms": round(float(np.median(cpu_ms)), 3),
        "cpu_p99_ms": round(float(np.percentile(cpu_ms, 99)), 3),
        "setup_ms": round(setup_ms, 1),
        "threads": 1,
        "method": "rebuild" if getattr(rig.body, "deforms", False) else method,
        "profile": rig.profile.name,
        "body": body,
        "distance_m": distance,
        "beams": rig.profile.returns_per_frame,
        "body_triangles": int(len(rig.body.triangles)),
        "points_per_frame": float(np.median(points)),
        "foreground_per_frame": float(np.median(fg)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.bench", description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=200)
    ap.add_argument("--distance", type=float, default=3.0)
    ap.add_argument("--method", choices=("instanced", "rebuild"), default="instanced")
    ap.add_argument("--clip", default=None, help="a BVH clip (default: the bundled demo clip)")
    ap.add_argument("--body", default="random",
                    help="random (a capsule body), mesh (a skinned body) or any --body of movin simulate")
    ap.add_argument("--compare", action="store_true",
                    help="every sensor profile, capsule body against mesh body, in one run (one JSON line each)")
    args = ap.parse_args(argv)
    if args.compare:
        from formats.profiles import PROFILES

        for name in PROFILES:
            for body in ("random", "mesh"):
                print(json.dumps(bench_frame(args.n, clip=args.clip, distance=args.distance, body=body,
                                             profile=name)), flush=True)
        return 0
    print(json.dumps(bench_frame(args.n, clip=args.clip, distance=args.distance, method=args.method,
                                 body=args.body)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
