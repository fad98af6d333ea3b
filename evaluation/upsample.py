"""The 60 fps poses against 60 Hz ground truth: every upsampler row on the same 20 Hz poses.

``collect`` runs the live tracker on a split's clips (``evaluation.evaluate.evaluate_clip``, the
model with IK and smoothing, the bodies ``movin evaluate`` draws) and keeps its 20 Hz poses with the
session's clock and body; ``score`` upsamples them with each method through ``tracker.upsample``
(the live stream's causal path, ``upsample_poses``) and scores them with ``model.metrics`` at 60 Hz
against the clip on the same body resampled to 60 Hz from the same first frame
(``sim.session.ground_truth_at_rate``).

Rows are scored at the time each pose depicts: a forecast depicts its grid time; the delayed
interpolation depicts one sensor frame earlier (``delay_ms`` says by how much it lags), and the
``display`` columns score every row at the grid time it is shown instead.

Snap: for each pair of consecutive steps, the largest joint displacement (world positions, cm). A
*correction jump* ends on the first step made from a new frame; a *forecast jump* lies between two
steps of one forecast. ``snap_ratio`` = the largest correction jump / the largest forecast jump.

    python -m evaluation.upsample collect --split style --side val --max-clips 12
    python -m evaluation.upsample score --split style --side val --settle 0.2 0.35 0.5
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "runs" / "upsample"
ROW = "MOVIN (ours)"


def cache_path(split: str, side: str) -> Path:
    return CACHE / f"{split}-{side}.pkl"


def collect(split: str, side: str, *, max_clips: int, seed: int = 2024, motion: Path | None = None,
            checkpoint: str | None = None, max_frames: int = 0) -> Path:
    """Run the shipped model on the split's clips (as ``movin evaluate`` picks and seeds them) and
    keep each clip's 20 Hz poses, clock and body."""
    from evaluation.evaluate import _split_clips, evaluate_clip
    from model.runtime import PoseEstimator
    from model.smoothing import SmoothingConfig

    motion = motion or REPO.parent / "shared" / "motion" / "bandai-namco"
    clips = _split_clips(motion, split, side)
    if max_clips and len(clips) > max_clips:
        clips = [clips[i] for i in np.linspace(0, len(clips) - 1, max_clips).round().astype(int)]
    body = "original" if split == "clip" else "random"
    est = PoseEstimator.from_checkpoint(checkpoint)
    out = []
    for ci, clip in enumerate(clips):
        t0 = time.perf_counter()
        res = evaluate_clip(clip, {ROW: (est, True, SmoothingConfig())}, seed=seed + ci, body=body,
                            max_frames=max_frames)
        out.append({"clip": str(clip), "pred": res["pred"][ROW], "gt": res["gt"], "timestamps": res["timestamps"],
                    "body": res["body"], "floor_y": res["floor_y"], "rate_hz": res["rate_hz"]})
        print(f"{ci + 1}/{len(clips)} {clip.name}: {len(res['timestamps'])} frames, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    path = cache_path(split, side)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps({"split": split, "side": side, "checkpoint": checkpoint, "clips": out}))
    return path


def ground_truth_60(item: dict, rate_hz: float = 60.0) -> dict[str, np.ndarray]:
    """The clip on the session's body at ``rate_hz``, from the session's first clip frame."""
    from sim.body import BodyShape
    from sim.session import ground_truth_at_rate

    gt = ground_truth_at_rate(item["clip"], BodyShape.from_json(item["body"]), item["floor_y"], rate_hz,
                              item["rate_hz"])
    g_pos, _ = gt.fk()
    return {"positions": g_pos, "rotations": gt.l_rotations, "root": gt.l_translations[:, 1],
            "offsets": gt.skeleton.offsets}


def _poses(item: dict) -> list:
    from model.pose import PoseFrame

    pred = item["pred"]
    frames = []
    for k, t in enumerate(item["timestamps"]):
        if not pred["has_pose"][k]:
            frames.append((float(t), None))
            continue
        frames.append((float(t), PoseFrame(pred["root"][k], pred["rotations"][k], pred["offsets"][k],
                                           pred["contacts"][k], pred["positions"][k])))
    return frames


def upsample_clip(item: dict, method: str, *, settle: float, checkpoint: str | None = None) -> dict:
    """One clip's 60 Hz steps through the live causal path -> arrays on the 60 Hz ground-truth grid
    (at the depicted time, and at the display time), and the steps' jumps."""
    from tracker.upsample import make_upsampler, upsample_poses

    up = make_upsampler(method, checkpoint=checkpoint, settle=settle)
    steps = upsample_poses(up, _poses(item))
    t0 = float(item["timestamps"][0])  # the clip's first frame
    rate = up.rate_hz
    return {"steps": steps, "t0": t0, "rate": rate, "delay_s": up.forecaster.delay_s}


def _grid(steps: list, t0: float, rate: float, n: int, shift_s: float) -> dict[str, np.ndarray]:
    J = steps[0].pose.positions.shape[0] if steps else 22
    pos = np.full((n, J, 3), np.nan)
    rot = np.tile(np.array([0.0, 0, 0, 1]), (n, J, 1))
    root = np.full((n, 3), np.nan)
    for s in steps:
        m = int(round((s.time + shift_s - t0) * rate))
        if 0 <= m < n:
            pos[m], rot[m], root[m] = s.pose.positions, s.pose.rotations, s.pose.root_position
    return {"positions": pos, "rotations": rot, "root": root}


def jumps(steps: list) -> tuple[np.ndarray, np.ndarray]:
    """(correction jumps, forecast jumps): the largest joint displacement (m) between consecutive
    steps, split by whether the later step is a correction."""
    corr, fore = [], []
    for a, b in zip(steps, steps[1:]):
        if b.step != a.step + 1:
            continue
        d = float(np.linalg.norm(b.pose.positions - a.pose.positions, axis=-1).max())
        (corr if b.corrected else fore).append(d)
    return np.array(corr), np.array(fore)


def score(items: list[dict], method: str, *, settle: float, checkpoint: str | None = None,
          gts: list[dict] | None = None) -> dict:
    """The metrics of one method over the clips: at the depicted time, at the display time, the
    20 Hz frames' own, snap statistics."""
    from model.metrics import MetricAccumulator

    acc, acc_disp, acc20 = MetricAccumulator(fps=60.0), MetricAccumulator(fps=60.0), MetricAccumulator(fps=20.0)
    corr_all, fore_all = [], []
    n_steps = 0
    for i, item in enumerate(items):
        gt = gts[i] if gts is not None else ground_truth_60(item)
        n = len(gt["positions"])
        res = upsample_clip(item, method, settle=settle, checkpoint=checkpoint)
        steps = res["steps"]
        n_steps += len(steps)
        for a, shift in ((acc, 0.0), (acc_disp, res["delay_s"])):
            pred = _grid(steps, res["t0"], res["rate"], n, shift)
            valid = np.isfinite(pred["root"]).all(axis=1)
            filled = {k: np.where(np.isfinite(v), v, 0.0) if k != "rotations" else v for k, v in pred.items()}
            a.add(filled, {**gt, "valid": valid})
        pred20 = item["pred"]
        valid20 = np.isfinite(pred20["root"]).all(axis=1) & pred20["has_pose"]
        acc20.add({k: np.where(np.isfinite(v), v, 0.0) if k in ("positions", "root") else v
                   for k, v in pred20.items() if k != "has_pose"}, {**item["gt"], "valid": valid20})
        c, f = jumps(steps)
        corr_all.append(c)
        fore_all.append(f)
    corr, fore = np.concatenate(corr_all), np.concatenate(fore_all)
    r, rd, r20 = acc.result(), acc_disp.result(), acc20.result()
    keep = ("joint_pos_cm", "joint_pos_heading_cm", "joint_rot_deg", "jitter", "jitter_gt", "jitter_ratio",
            "pelvis_pos_cm", "n_frames")
    out = {k: r.get(k) for k in keep}
    out.update({f"display_{k}": rd.get(k) for k in ("joint_pos_cm", "pelvis_pos_cm")})
    out.update({f"frames20_{k}": r20.get(k) for k in ("joint_pos_cm", "jitter_ratio", "n_frames")})
    out["mjpe_ratio"] = out["joint_pos_cm"] / out["frames20_joint_pos_cm"]
    out["delay_ms"] = res["delay_s"] * 1e3 if items else 0.0
    out["steps"] = n_steps
    out["jump_correction_max_cm"] = float(corr.max() * 100) if corr.size else float("nan")
    out["jump_forecast_max_cm"] = float(fore.max() * 100) if fore.size else float("nan")
    out["jump_correction_p99_cm"] = float(np.percentile(corr, 99) * 100) if corr.size else float("nan")
    out["jump_forecast_p99_cm"] = float(np.percentile(fore, 99) * 100) if fore.size else float("nan")
    out["jump_correction_mean_cm"] = float(corr.mean() * 100) if corr.size else float("nan")
    out["jump_forecast_mean_cm"] = float(fore.mean() * 100) if fore.size else float("nan")
    out["snap_ratio"] = out["jump_correction_max_cm"] / out["jump_forecast_max_cm"]
    return out


def _load(split: str, side: str) -> list[dict]:
    path = cache_path(split, side)
    if not path.is_file():
        raise FileNotFoundError(f"no cached poses at {path}: run `python -m evaluation.upsample collect "
                                f"--split {split} --side {side}` first")
    return pickle.loads(path.read_bytes())["clips"]


def format_rows(rows: dict[str, dict]) -> str:
    cols = (("joint_pos_cm", "MJPE cm", "{:.2f}"), ("mjpe_ratio", "×20 Hz", "{:.3f}"),
            ("display_joint_pos_cm", "MJPE@shown", "{:.2f}"), ("jitter_ratio", "jitter/GT", "{:.2f}"),
            ("pelvis_pos_cm", "MPPE cm", "{:.2f}"), ("delay_ms", "delay ms", "{:.0f}"),
            ("jump_correction_max_cm", "corr max", "{:.2f}"), ("jump_forecast_max_cm", "fcst max", "{:.2f}"),
            ("snap_ratio", "snap", "{:.2f}"), ("jump_correction_p99_cm", "corr p99", "{:.2f}"),
            ("jump_forecast_p99_cm", "fcst p99", "{:.2f}"))
    head = "| row | " + " | ".join(c[1] for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(fmt.format(r[k]) if r.get(k) is not None else "–"
                                                 for k, _, fmt in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evaluation.upsample", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="run the model on a split's clips and keep the 20 Hz poses")
    s = sub.add_parser("score", help="score every upsampler on the cached poses")
    for p in (c, s):
        p.add_argument("--split", choices=("clip", "style", "content"), default="style")
        p.add_argument("--side", choices=("val", "test"), default="val")
    c.add_argument("--max-clips", type=int, default=20)
    c.add_argument("--max-frames", type=int, default=0)
    c.add_argument("--checkpoint", help="the pose model (default: the shipped weights)")
    c.add_argument("--seed", type=int, default=2024)
    s.add_argument("--methods", nargs="*", default=["learned", "constant-velocity", "interpolation"])
    s.add_argument("--settle", type=float, nargs="*", default=None,
                   help="settle rates to try (default: the shipped one)")
    s.add_argument("--upsampler", help="learned upsampler weights (default: tracker/weights/upsampler.pt)")
    s.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    if args.cmd == "collect":
        print(collect(args.split, args.side, max_clips=args.max_clips, checkpoint=args.checkpoint,
                      seed=args.seed, max_frames=args.max_frames))
        return 0
    from tracker.upsample import SETTLE

    items = _load(args.split, args.side)
    gts = [ground_truth_60(it) for it in items]
    rows = {}
    for method in args.methods:
        for settle in args.settle or [SETTLE]:
            t0 = time.perf_counter()
            rows[f"{method}, settle {settle:g}"] = score(items, method, settle=settle, checkpoint=args.upsampler,
                                                         gts=gts)
            print(f"{method} settle {settle:g}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    print(f"{args.split} split, {args.side} side, {len(items)} clips")
    print(format_rows(rows))
    if args.json:
        Path(args.json).write_text(json.dumps({"split": args.split, "side": args.side, "clips": len(items),
                                               "rows": rows}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
