"""`movin dataset`: BVH clips -> simulated sessions -> the live calibration and segmentation ->
a training cache of shards with the paper's features and precomputed point groupings.

Splits (`model.splits`): by clip, by whole style and by whole kind of motion; only the clip
split's training side is ever built for training (`train/`), its validation side into `val/`.
The held-out styles and contents are never simulated here. Each training clip gives
`--variations` sessions on skinned mesh bodies of the training draw (`sim.mesh_body`; `--body
capsule`: the first as captured, on the clip's own body for every other clip, the others on
random capsule bodies, `sim.body.SHAPE_RANGES`), every second one mirrored left-right
(`model.augment.mirror_motion`) and half of them time-warped to 0.6-1.6 times the speed
(`model.augment.time_warp`); sensor 1.5-6 m away at 0.5-2.5 m height. The cache is resumable:
each (clip, variation) shard is written atomically and skipped when it exists.
"""

from __future__ import annotations

import argparse
import json
import os
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.augment import mirror_motion, time_warp
from model.bvh import read_bvh
from model.config import MovinConfig
from model.features import pose_features
from model.pointops import precompute_groups
from model.rotations import quat_from_matrix, quat_mul
from model.skeleton import bandai_skeleton
from model.splits import partition

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MOTION = REPO.parent / "shared" / "motion" / "bandai-namco"
SPLITS = ("train", "val", "test")  # the cache's folders: the clip split's sides


def hash_index(name: str) -> int:
    """A stable small integer from a name (Python's hash() changes between runs)."""
    return sum(name.encode()) % 9973


def find_clips(motion_dir: Path, unpack_dir: Path) -> dict[tuple[str, str], list[Path]]:
    """All clips of the shared archives (unpacked into `unpack_dir` once) -> {(split, side): clips}
    (`model.splits.partition`)."""
    per_archive: list[list[Path]] = []
    archives = sorted(Path(motion_dir).glob("*.tar.gz"))
    if not archives:
        raise FileNotFoundError(f"no motion archives (*.tar.gz) in {motion_dir}")
    for archive in archives:
        name = archive.name.removesuffix(".tar.gz")
        found = sorted(unpack_dir.glob(f"*{name.split('-subset')[0].split('dataset')[1]}/data/*.bvh"))
        if not found:
            unpack_dir.mkdir(parents=True, exist_ok=True)
            with tarfile.open(archive) as tar:
                members = [m for m in tar.getmembers() if m.name.endswith((".bvh", ".json", ".txt"))]
                tar.extractall(unpack_dir, members=members, filter="data")
            found = sorted(unpack_dir.glob(f"*{name.split('-subset')[0].split('dataset')[1]}/data/*.bvh"))
        per_archive.append(found)
    return partition(per_archive)


def to_calibrated_world(T_cal_clip: np.ndarray, root_positions: np.ndarray, rotations: np.ndarray):
    """Move clip-world ground truth into the calibrated world: (F, 3) root, (F, J, 4) local rots."""
    R = T_cal_clip[:3, :3]
    root = root_positions @ R.T + T_cal_clip[:3, 3]
    rot = rotations.copy()
    rot[:, 1] = quat_mul(quat_from_matrix(R)[None], rotations[:, 1])
    return root, rot


@dataclass
class SessionFrames:
    """One simulated session after the live calibration and segmentation."""

    sampled: np.ndarray  # (F, N, 3) world
    valid: np.ndarray  # (F, N)
    T_cal_clip: np.ndarray  # (4, 4)
    seg_time_ms: float


def calibrate_and_segment(session: dict, cfg: MovinConfig) -> SessionFrames:
    """The live calibration and segmentation of a simulated session (its arrays, read through the
    one session-file reader, `formats.session_file.SessionFile`)."""
    from calibration.policy import calibrate_session
    from calibration.segment import Segmenter
    from formats.session_file import SessionFile

    sf = session if isinstance(session, SessionFile) else SessionFile(session)
    frames = sf.frames()
    n_empty = sf.empty_frames
    calibration = calibrate_session(frames[:n_empty], sf)
    seg = Segmenter(calibration)
    clip_frames = frames[n_empty:]
    sampled = np.zeros((len(clip_frames), cfg.n_points, 3), np.float32)
    valid = np.zeros((len(clip_frames), cfg.n_points), bool)
    t0 = time.perf_counter()
    for i, f in enumerate(clip_frames):
        s = seg.apply(f)
        sampled[i], valid[i] = s.sampled, s.valid
    seg_ms = (time.perf_counter() - t0) * 1000 / max(1, len(clip_frames))
    T_cal_clip = calibration.T_world_sensor @ np.linalg.inv(sf.T_world_sensor)
    return SessionFrames(sampled, valid, T_cal_clip, seg_ms)


def frame_centroids(sampled: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(F, 3) horizontal centroid of each frame's valid points (y = 0); frames without points
    keep the last known centroid (the first known one before any)."""
    F = len(sampled)
    c = np.full((F, 3), np.nan)
    n = valid.sum(1)
    has = n > 0
    c[has] = (sampled[has] * valid[has, :, None]).sum(1) / n[has, None]
    c[:, 1] = 0.0
    if not has.any():
        return np.zeros((F, 3))
    last = c[np.argmax(has)]
    for i in range(F):
        if has[i]:
            last = c[i]
        else:
            c[i] = last
    return c


def point_cache(sampled: np.ndarray, valid: np.ndarray, centroids: np.ndarray, cfg: MovinConfig) -> dict:
    """Centred points and their groupings for every frame."""
    F = len(sampled)
    centred = np.where(valid[..., None], sampled - centroids[:, None], 0.0).astype(np.float32)
    S1, K1, S2, K2 = cfg.sa1[0], cfg.sa1[2], cfg.sa2[0], cfg.sa2[2]
    out = {
        "c1": np.zeros((F, S1), np.uint8), "g1": np.zeros((F, S1, K1), np.uint8),
        "c2": np.zeros((F, S2), np.uint8), "g2": np.zeros((F, S2, K2), np.uint8),
    }
    for i in range(F):
        groups = precompute_groups(centred[i], valid[i], sa1=cfg.sa1, sa2=cfg.sa2)
        for k, v in groups.items():
            out[k][i] = v
    out["points"] = centred.astype(np.float16)
    out["present"] = valid.any(1)
    return out


@dataclass(frozen=True)
class Variation:
    """How one training session of a clip differs from the clip as captured."""

    body: str = "original"  # "original" or "random" (capsules), "mesh" (the training draw)
    mirror: bool = False
    speed: float = 1.0

    @classmethod
    def draw(cls, clip: Path, v: int, rng: np.random.Generator, bodies: str = "mesh") -> Variation:
        """bodies "mesh": every session on a skinned body of the training draw (`sim.mesh_body`);
        "capsule": the clip's own skeleton for v0 of every other clip, random capsule bodies otherwise."""
        random_body = "mesh" if bodies == "mesh" else "random"
        if v == 0:  # as captured; every other clip on a random body
            return cls(random_body if bodies == "mesh" or hash_index(clip.name) % 2 else "original")
        speed = float(rng.uniform(0.6, 1.6)) if rng.uniform() < 0.5 else 1.0
        return cls(random_body, mirror=v % 2 == 1, speed=speed)


def training_profile(name: str):
    """A sensor profile as the training cache simulates it: its pattern, range limits and noise,
    at the cache's 20 Hz (the model's history counts 20 Hz frames in training). A rosette then
    gathers half a 10 Hz frame's returns: its pattern is sparser than live, never denser."""
    from dataclasses import replace

    from formats.profiles import get_profile
    from model.runtime import HISTORY_RATE_HZ

    return replace(get_profile(name), rate_hz=float(HISTORY_RATE_HZ))


def build_sequence(clip: Path, seed: int, body: str, cfg: MovinConfig, *, mirror: bool = False,
                   speed: float = 1.0, profile: str | None = None) -> dict:
    """One simulated training session of ``clip`` -> the cache's arrays. profile: a sensor profile
    name (``formats.profiles``) to see the clip through instead of the ML-X grid (its range noise
    scales the drawn noise, which is the ML-X's, as ``sim.variations`` does)."""
    from formats.profiles import PROFILES
    from sim.session import simulate_session

    motion = read_bvh(clip, fps=None if speed != 1.0 else 20)
    if speed != 1.0:
        motion = time_warp(motion, speed, fps=20)
    if mirror:
        motion = mirror_motion(motion)
    rng = np.random.default_rng(seed)
    sensor = dict(
        sensor_height=float(rng.uniform(0.5, 2.5)), distance=float(rng.uniform(1.5, 6.0)),
        roll_deg=float(rng.normal(0.0, 2.0)), noise_std=float(rng.uniform(0.005, 0.025)),
        dropout=float(rng.uniform(0.0, 0.05)),
    )
    if profile is not None and profile != "mlx":
        sensor["profile"] = training_profile(profile)
        sensor["noise_std"] *= sensor["profile"].range_std / PROFILES["mlx"].range_std
    session = simulate_session(motion, seed=seed, empty_frames=10, body=body, **sensor)
    sf = calibrate_and_segment(session, cfg)
    n_empty = int(session["empty_frames"])
    root = session["gt_root_positions"][n_empty:]
    rot = session["gt_rotations"][n_empty:]
    root, rot = to_calibrated_world(sf.T_cal_clip, root, rot)
    centroids = frame_centroids(sf.sampled, sf.valid)
    skeleton = bandai_skeleton().with_offsets(session["gt_offsets"])
    g, x, _ = pose_features(skeleton, root, rot, session["gt_contacts"][n_empty:].astype(np.float64), centroids)
    seq = point_cache(sf.sampled, sf.valid, centroids, cfg)
    seq.update(g=g, x=x, centroids=centroids.astype(np.float32), offsets=session["gt_offsets"].astype(np.float32))
    seq["seg_ms"] = np.float32(sf.seg_time_ms)
    seq["sensor_profile"] = np.array(profile or "mlx")
    return seq


def parse_profiles(text: str) -> list[str]:
    """``--profiles``: comma-separated profile names, or ``all`` -> the names, checked."""
    from formats.profiles import PROFILES

    names = list(PROFILES) if text.strip() == "all" else [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in PROFILES]
    if unknown or not names:
        raise SystemExit(f"movin dataset: --profiles takes names from {', '.join(PROFILES)} or 'all'; "
                         f"got {text!r}" + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
    return names


def _atomic_savez(path: Path, **arrays) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def cmd_dataset(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="movin dataset", description=__doc__.split("\n\n")[0])
    ap.add_argument("--motion", type=Path, default=DEFAULT_MOTION, help="folder with the motion archives")
    ap.add_argument("-o", "--out", type=Path, default=REPO / "data" / "cache")
    ap.add_argument("--unpack", type=Path, default=REPO / "data")
    ap.add_argument("--variations", type=int, default=1, help="simulated sessions per training clip")
    ap.add_argument("--max-clips", type=int, default=0, help="limit clips per split (0: all)")
    ap.add_argument("--splits", default="train,val", help="sides of the clip split to build (train, val, test)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--part", default="0/1", help="i/n: build only every n-th session from the i-th (parallel runs)")
    ap.add_argument("--body", choices=("mesh", "capsule"), default="mesh",
                    help="mesh: skinned Anny bodies of the training draw (never the held-out phenotypes); "
                         "capsule: the capsule bodies of sim.body (the clip's own skeleton and random ones)")
    ap.add_argument("--profiles", default="mlx",
                    help="sensor profiles (formats.profiles) the training sessions are drawn from, comma-separated, "
                         "or 'all'; each session's own draw (validation stays on the ML-X)")
    args = ap.parse_args(argv)
    profiles = parse_profiles(args.profiles)
    part, n_parts = (int(v) for v in args.part.split("/"))
    from tqdm import tqdm

    cfg = MovinConfig()
    clips = find_clips(args.motion, args.unpack)
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for side in args.splits.split(","):
        if side not in SPLITS:
            raise SystemExit(f"movin dataset: --splits takes train, val, test; got {side!r}")
        chosen = clips[("clip", side)][: args.max_clips] if args.max_clips else clips[("clip", side)]
        n_var = args.variations if side == "train" else 1
        for ci, clip in enumerate(chosen):
            for v in range(n_var):
                jobs.append((side, clip, v, args.seed * 100003 + ci * 101 + v * 7 + SPLITS.index(side) * 1000003))
    (args.out / "split.json").write_text(json.dumps({f"{s}/{side}": [c.name for c in v]
                                                     for (s, side), v in clips.items()}, indent=1))
    done = 0
    jobs = jobs[part::n_parts]
    bar = tqdm(jobs, desc=f"dataset {part}/{n_parts}", unit="session")
    for split, clip, v, seed in bar:
        path = args.out / split / f"{clip.stem}__v{v}.npz"
        if path.exists():
            continue
        path.parent.mkdir(exist_ok=True)
        # Training sees many bodies, mirrored and time-warped motion (Variation); validation as captured.
        var = (Variation.draw(clip, v, np.random.default_rng(seed + 17), args.body) if split == "train"
               else Variation("mesh" if args.body == "mesh" else "original"))
        profile = profiles[int(np.random.default_rng(seed + 29).integers(len(profiles)))] if split == "train" else None
        try:
            seq = build_sequence(clip, seed, var.body, cfg, mirror=var.mirror, speed=var.speed, profile=profile)
        except Exception as exc:  # a clip that cannot be simulated is reported and skipped
            bar.write(f"skip {clip.name} v{v}: {type(exc).__name__}: {exc}")
            continue
        _atomic_savez(path, **seq)
        done += 1
        bar.set_postfix(frames=len(seq["g"]), seg_ms=f"{float(seq['seg_ms']):.2f}", sensor=profile or "mlx")
    print(f"dataset: wrote {done} new sequences to {args.out}")
    return 0
