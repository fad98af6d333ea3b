"""Train the learned upsampler (``tracker.upsample.ForecastNet``) on the mocap clips at 60 Hz.

Data: the clip split's training side only (``model.splits``), each clip resampled to 60 Hz and
its root folded into the pelvis (as the live poses carry it). A sample is a 60 Hz frame i: the
network sees the frames i, i-3, i-6, i-9 (20 Hz apart, as the sensor gives them) and learns the
motion of the six 60 Hz steps after i, as a correction of the constant-velocity forecast. The
inputs get noise (``--rot-noise`` rad per joint, ``--root-noise`` m) so that it does not trust a
noisy velocity; the targets are the clean motion deltas, applied to the noisy newest frame as the
live path applies them.

    python -m evaluation.upsample_train -o tracker/weights/upsampler.pt

One core, a few minutes. The settings and the upsampler are chosen on the style split's
validation side (``python -m evaluation.upsample score --side val``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def load_clips(motion: Path, max_clips: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(pelvis (F, 3), local rotations (F, J, 4)) of each training clip at 60 Hz."""
    from evaluation.dataset import find_clips
    from model.bvh import read_bvh
    from model.splits import training_clips
    from sim.body import fold_root

    clips = training_clips(find_clips(motion, REPO / "data"))
    if max_clips and len(clips) > max_clips:
        clips = [clips[i] for i in np.linspace(0, len(clips) - 1, max_clips).round().astype(int)]
    out = []
    for clip in clips:
        m = fold_root(read_bvh(clip, fps=60.0))
        out.append((m.l_translations[:, 1].copy(), m.l_rotations.copy()))
    return out


def windows(clips: list, cfg) -> list[tuple[int, int]]:
    span = 3 * (cfg.past - 1)
    return [(c, i) for c, (root, _) in enumerate(clips) for i in range(span, len(root) - cfg.steps)]


def batch(clips: list, index: list[tuple[int, int]], cfg, rng: np.random.Generator, *, rot_noise: float,
          root_noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Inputs (B, n_in) and targets (B, n_out) (unnormalised) of the given windows."""
    from model.rotations import quat_from_axis_angle
    from tracker.upsample import forecast_features, log_delta

    past = np.arange(-3 * (cfg.past - 1), 1, 3)  # (P,) 60 Hz offsets of the frames it sees
    ahead = np.arange(1, cfg.steps + 1)
    roots = np.stack([clips[c][0][i + past] for c, i in index])  # (B, P, 3)
    rots = np.stack([clips[c][1][i + past] for c, i in index])  # (B, P, J, 4)
    f_roots = np.stack([clips[c][0][i + ahead] for c, i in index])  # (B, S, 3)
    f_rots = np.stack([clips[c][1][i + ahead] for c, i in index])  # (B, S, J, 4)
    B, P, J = rots.shape[:3]
    clean_rot1 = rots[:, -1, 1:].copy()
    clean_root1 = roots[:, -1].copy()
    if rot_noise > 0:
        from model.rotations import quat_mul

        noise = quat_from_axis_angle(rng.normal(0.0, rot_noise, (B, P, J - 1, 3)))
        rots = rots.copy()
        rots[:, :, 1:] = quat_mul(rots[:, :, 1:], noise)
    if root_noise > 0:
        roots = roots + rng.normal(0.0, root_noise, roots.shape)
    times = (past[None] / 60.0).repeat(B, 0)
    x, base_rot, base_root, R = forecast_features(times, roots, rots, cfg)
    t_rot = log_delta(clean_rot1[:, None], f_rots[:, :, 1:])  # (B, S, J-1, 3) the clean motion
    t_root = np.einsum("bji,bsj->bsi", R, f_roots - clean_root1[:, None])  # (B, S, 3)
    y = np.concatenate([(t_rot - base_rot).reshape(B, cfg.steps, -1), t_root - base_root], -1).reshape(B, -1)
    return x.astype(np.float32), y.astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evaluation.upsample_train", description=__doc__.split("\n")[0])
    ap.add_argument("-o", "--output", type=Path, default=REPO / "tracker" / "weights" / "upsampler.pt")
    ap.add_argument("--motion", type=Path, default=REPO.parent / "shared" / "motion" / "bandai-namco")
    ap.add_argument("--max-clips", type=int, default=0)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--rot-noise", type=float, default=0.02)
    ap.add_argument("--root-noise", type=float, default=0.005)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import torch

    from tracker.upsample import ForecastConfig, build_forecast_net

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()
    cfg = ForecastConfig(hidden=args.hidden)
    clips = load_clips(args.motion, args.max_clips)
    index = windows(clips, cfg)
    print(f"{len(clips)} training clips, {len(index)} windows ({time.perf_counter() - t_start:.0f} s)", flush=True)
    sample = [index[i] for i in rng.choice(len(index), min(20000, len(index)), replace=False)]
    xs, ys = batch(clips, sample, cfg, rng, rot_noise=args.rot_noise, root_noise=args.root_noise)
    x_mean, x_std = xs.mean(0), np.maximum(xs.std(0), 1e-4)
    y_std = np.maximum(ys.std(0), 1e-4)
    net = build_forecast_net(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    base = float(np.mean((ys / y_std) ** 2))  # the constant-velocity forecast's loss (output 0)
    log = []
    for step in range(1, args.steps + 1):
        pick = [index[i] for i in rng.integers(0, len(index), args.batch)]
        x, y = batch(clips, pick, cfg, rng, rot_noise=args.rot_noise, root_noise=args.root_noise)
        xb = torch.from_numpy((x - x_mean) / x_std)
        yb = torch.from_numpy(y / y_std)
        loss = torch.mean((net(xb) - yb) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0 or step == 1:
            log.append({"step": step, "loss": loss.item(), "cv_loss": base})
            print(f"step {step}: loss {loss.item():.4f} (constant velocity {base:.4f}), "
                  f"{time.perf_counter() - t_start:.0f} s", flush=True)
    wall = time.perf_counter() - t_start
    args.output.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": asdict(cfg), "state_dict": net.state_dict(), "x_mean": x_mean, "x_std": x_std,
                "y_std": y_std, "train": {k: str(v) for k, v in vars(args).items()}, "wall_s": wall,
                "clips": len(clips), "windows": len(index), "log": log}, args.output)
    print(json.dumps({"output": str(args.output), "wall_s": round(wall, 1), "final_loss": log[-1]["loss"],
                      "cv_loss": base}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
