"""`movin simulate CLIP.bvh -o session.npz`: a LiDAR session from a motion clip.

The session file's keys are documented in docs/session-format.md; how the simulator works in
docs/simulator.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="movin simulate",
        description="Simulate a LiDAR session from a BVH clip (default: the paper's 56x192 solid-state "
                    "sensor at 20 Hz; --sensor for another scan pattern).",
    )
    from formats.profiles import PROFILES

    ap.add_argument("--sensor", default="mlx", choices=tuple(PROFILES), metavar="PROFILE",
                    help=f"sensor profile: {', '.join(PROFILES)} (default mlx; docs/simulator.md)")
    ap.add_argument("clips", nargs="+", metavar="CLIP",
                    help="a BVH clip with the Bandai Namco skeleton (any frame rate; resampled to the sensor's); "
                         "two or three clips: as many performers, each on a path of --layout (sim.people)")
    ap.add_argument("--layout", default="cross", choices=("cross", "behind", "meet"),
                    help="with several clips: cross (they pass each other, one hidden behind the other), "
                         "behind (one passes behind the other), meet (they walk up to each other); default cross")
    ap.add_argument("-o", "--output", help="session file to write (.npz)")
    ap.add_argument("--seed", type=int, default=0, help="everything random comes from it (default 0)")
    ap.add_argument("--empty-frames", type=int, default=0, metavar="N",
                    help="frames of the empty room before the clip starts (default 0)")
    ap.add_argument("--body", action="append", type=_body_arg, metavar="BODY",
                    help="original: capsules on the clip's skeleton; random: capsules, proportions from the "
                         "seed; mesh: a skinned Anny body drawn from the seed (training draw); mesh-test: one "
                         "of the held-out phenotypes; mesh:height=0.6,weight=0.7,clothing=skirt,... (or "
                         "stature=1.62 in metres, age_years=30): explicit values (docs/simulator.md); default "
                         "original. With several clips, once for all or once per clip, in their order")
    ap.add_argument("--sensor-height", type=float, default=1.0, metavar="M",
                    help="sensor height above the floor, metres (default 1.0)")
    ap.add_argument("--distance", type=float, default=3.0, metavar="M",
                    help="sensor distance from the clip's mean pelvis position, metres (default 3.0)")
    ap.add_argument("--heading", type=float, default=None, metavar="DEG",
                    help="direction the sensor looks, degrees about +y (0 = along +z); default: from the seed")
    ap.add_argument("--pitch", type=float, default=None, metavar="DEG",
                    help="sensor pitch, degrees up; default: centre the performer vertically")
    ap.add_argument("--roll", type=float, default=0.0, metavar="DEG", help="sensor roll, degrees (default 0)")
    ap.add_argument("--noise", type=float, default=None, metavar="M",
                    help="range noise std, metres (default: the profile's, 0.015 for mlx)")
    ap.add_argument("--dropout", type=float, default=None, metavar="P",
                    help="probability that a return is lost (default: the profile's, 0.01 for mlx)")
    ap.add_argument("--body-dropout", type=float, default=0.0, metavar="P",
                    help="further probability that a return from the performer is lost (default 0)")
    ap.add_argument("--room", default="random", choices=("random", "floor", "none"),
                    help="random: walls, ceiling and props from the seed; floor: a floor only")
    ap.add_argument("--gt-bvh", metavar="GT.bvh",
                    help="write the ground-truth motion (sensor rate, on the body simulated) as BVH; several "
                         "clips: one file per performer, GT.p1.bvh, GT.p2.bvh, ... in the order of the clips")
    ap.add_argument("--gt-rate", type=float, default=None, metavar="HZ",
                    help="write --gt-bvh at this rate instead (60: against `movin infer --rate 60`), from "
                    "the same first frame")
    ap.add_argument("--preview", metavar="PNG", help="draw one frame to a PNG")
    ap.add_argument("--preview-frame", type=int, default=None, metavar="K",
                    help="session frame to draw (counting empty frames); default: the clip's middle frame")
    return ap


def _body_arg(text: str) -> str:
    if text in ("original", "random", "mesh", "mesh-test"):
        return text
    if text.startswith("mesh:"):
        from sim.mesh_body import Phenotype

        try:
            Phenotype.parse(text[5:])
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return text
    raise argparse.ArgumentTypeError(
        f"{text[:80]!r}: expected original, random, mesh, mesh-test or mesh:name=value,...")


def _check_output(path: str | None, suffix: str, option: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if p.suffix.lower() != suffix:
        raise ValueError(f"{option} {path!r}: the file name must end in {suffix}")
    if not p.parent.exists():
        raise ValueError(f"{option} {path!r}: folder {str(p.parent)!r} does not exist")
    return p


def cmd_simulate(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    from model.bvh import BVHError

    bodies = args.body or ["original"]
    if len(args.clips) > 1:
        return _simulate_people(args, bodies)
    args.clip = args.clips[0]
    args.body = bodies[0]
    if len(bodies) > 1:
        print("movin simulate: error: one clip, one --body", file=sys.stderr)
        return 2

    try:
        out = _check_output(args.output, ".npz", "-o")
        gt_path = _check_output(args.gt_bvh, ".bvh", "--gt-bvh")
        if args.gt_rate is not None and not (gt_path is not None and 1.0 <= args.gt_rate <= 1000.0):
            raise ValueError(f"--gt-rate {args.gt_rate:g}: needs --gt-bvh and a rate within 1..1000 Hz")
        preview = _check_output(args.preview, ".png", "--preview")
        if out is None and gt_path is None and preview is None:
            raise ValueError("nothing to write: give -o SESSION.npz, --gt-bvh GT.bvh and/or --preview PNG")
        if not Path(args.clip).is_file():
            raise ValueError(f"no BVH clip at {args.clip!r}")
        from formats.session_file import SessionFile
        from sim.session import Rig, save_session, session_arrays

        rig = Rig(
            args.clip, seed=args.seed, empty_frames=args.empty_frames, body=args.body,
            sensor_height=args.sensor_height, distance=args.distance, heading_deg=args.heading,
            pitch_deg=args.pitch, roll_deg=args.roll, noise_std=args.noise, dropout=args.dropout,
            body_dropout=args.body_dropout, room=args.room, profile=args.sensor,
        )
        frame = args.preview_frame
        if frame is None:
            frame = rig.empty_frames + rig.n_clip_frames // 2
        if preview is not None and not 0 <= frame < rig.n_frames:
            raise ValueError(f"--preview-frame {frame} out of range: the session has {rig.n_frames} frames "
                             f"(0..{rig.n_frames - 1})")
    except (ValueError, BVHError, FileNotFoundError, KeyError) as e:
        print(f"movin simulate: error: {e}", file=sys.stderr)
        return 2
    session = session_arrays(rig)
    sf = SessionFile(session)
    counts = np.diff(sf.offsets)
    fg = np.add.reduceat(sf.foreground.astype(np.int64), sf.offsets[:-1]) \
        if len(sf.foreground) else np.zeros(len(counts), dtype=np.int64)
    fg[counts == 0] = 0
    clip = slice(rig.empty_frames, None)
    m = rig.placement.mount
    if getattr(rig.body, "deforms", False):
        bones = rig.body.bone_lengths()
        print(f"mesh body: {rig.shape.to_json()}; {rig.body.n_vertices} vertices, {len(rig.body.triangles)} "
              f"triangles; thigh {bones[15]:.3f} m, shin {bones[16]:.3f} m, upper arm {bones[8]:.3f} m")
    print(f"simulated {rig.n_frames} frames ({rig.empty_frames} empty + {rig.n_clip_frames} of the clip, "
          f"{rig.spec.rate_hz:g} Hz) of {rig.profile.name}: {counts.mean():.0f} returns a frame, "
          f"{np.median(fg[clip]) if rig.n_clip_frames else 0:.0f} on the performer (median); sensor "
          f"{rig.placement.distance:.2f} m away, {rig.placement.sensor_height:.2f} m high, heading "
          f"{m.yaw_deg:.1f}°, pitch {m.pitch_deg:.1f}°")
    if out is not None:
        save_session(out, session)
        print(f"wrote {out}")
    if gt_path is not None:
        from model.bvh import write_bvh

        if args.gt_rate is None:
            write_bvh(gt_path, rig.gt, positions="all")
            print(f"wrote {gt_path} (ground truth, {rig.n_clip_frames} frames at {rig.spec.rate_hz:g} Hz; "
                  f"frame k is session frame {rig.empty_frames} + k)")
        else:
            from sim.session import ground_truth_at_rate

            gt = ground_truth_at_rate(args.clip, rig.shape, rig.floor_y, args.gt_rate, rig.spec.rate_hz)
            write_bvh(gt_path, gt, positions="all")
            ratio = args.gt_rate / rig.spec.rate_hz
            print(f"wrote {gt_path} (ground truth, {gt.n_frames} frames at {args.gt_rate:g} Hz; frame k is "
                  f"session frame {rig.empty_frames} + k / {ratio:g})")
    if preview is not None:
        from sim.preview import render_preview

        mesh = None
        if getattr(rig.body, "deforms", False) and frame >= rig.empty_frames:
            mesh = (rig.body_vertices(frame - rig.empty_frames), rig.body.triangles)
        render_preview(session, frame, preview, mesh=mesh)
        print(f"wrote {preview} (frame {frame})")
    return 0


def _simulate_people(args, bodies: list[str]) -> int:
    """``movin simulate A.bvh B.bvh [C.bvh]``: several performers (``sim.people``)."""
    from model.bvh import BVHError
    from sim.people import MAX_PERFORMERS, PeopleRig, gt_bvh_paths, people_session_arrays

    try:
        out = _check_output(args.output, ".npz", "-o")
        gt_path = _check_output(args.gt_bvh, ".bvh", "--gt-bvh")
        if out is None and gt_path is None:
            raise ValueError("nothing to write: give -o SESSION.npz and/or --gt-bvh GT.bvh")
        unsupported = [name for name, v in (("--preview", args.preview), ("--gt-rate", args.gt_rate),
                                            ("--heading", args.heading), ("--pitch", args.pitch)) if v is not None]
        if unsupported:
            raise ValueError(f"{', '.join(unsupported)}: not with several clips")
        if len(args.clips) > MAX_PERFORMERS:
            raise ValueError(f"{len(args.clips)} clips: at most {MAX_PERFORMERS} performers")
        if len(bodies) not in (1, len(args.clips)):
            raise ValueError(f"{len(bodies)} --body for {len(args.clips)} clips: give one, or one per clip")
        for clip in args.clips:
            if not Path(clip).is_file():
                raise ValueError(f"no BVH clip at {clip!r}")
        rig = PeopleRig(args.clips, layout=args.layout, seed=args.seed, empty_frames=args.empty_frames,
                        bodies=bodies if len(bodies) > 1 else bodies[0], profile=args.sensor,
                        sensor_height=args.sensor_height, room="floor" if args.room == "floor" else "random",
                        noise_std=args.noise, dropout=args.dropout, body_dropout=args.body_dropout)
    except (ValueError, BVHError, FileNotFoundError, KeyError) as e:
        print(f"movin simulate: error: {e}", file=sys.stderr)
        return 2
    session = people_session_arrays(rig)
    off = session["frame_offsets"]
    person = session["person"]
    seen = [np.median([np.count_nonzero(person[off[k]:off[k + 1]] == i + 1)
                       for k in range(rig.empty_frames, rig.n_frames)]) for i in range(rig.n_people)]
    print(f"simulated {rig.n_frames} frames ({rig.empty_frames} empty + {rig.n_clip_frames} of the clips, "
          f"{rig.spec.rate_hz:g} Hz) of {rig.profile.name}, {rig.n_people} performers ({args.layout}): "
          f"{np.diff(off).mean():.0f} returns a frame, on each performer (median) "
          f"{', '.join(f'{s:.0f}' for s in seen)}")
    if out is not None:
        from sim.session import save_session

        save_session(out, session)
        print(f"wrote {out}")
    if gt_path is not None:
        from model.bvh import write_bvh

        for rig_i, path in zip(rig.rigs, gt_bvh_paths(gt_path, rig.n_people), strict=True):
            write_bvh(path, rig_i.gt, positions="all")
            print(f"wrote {path} (ground truth, {rig.n_clip_frames} frames at {rig.spec.rate_hz:g} Hz; frame k "
                  f"is session frame {rig.empty_frames} + k)")
    return 0


def main() -> int:
    return cmd_simulate(sys.argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
