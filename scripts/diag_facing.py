"""Per-clip pelvis facing (yaw) error of checkpoints on the live validation's prepared clips.

    python scripts/diag_facing.py data/cache/live_val_KEY.pkl model/weights/movin.pt [MORE.pt ...]

The pickle is one side of the live validation (`evaluation.live_val.prepare_side`); each clip runs
through the live path (no IK, no smoothing) and prints its mean and median error in degrees and the
share of frames over 90 degrees (a body turned round).
"""

from __future__ import annotations

import pickle
import sys

import numpy as np

from evaluation.evaluate import run_rows
from model.rotations import quat_apply
from model.runtime import PoseEstimator


def yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad) of +z turned by the quaternions q (..., 4)."""
    f = quat_apply(q, np.broadcast_to(np.array([0.0, 0.0, 1.0]), q.shape[:-1] + (3,)))
    return np.arctan2(f[..., 0], f[..., 2])


def main(pkl: str, checkpoints: list[str]) -> None:
    with open(pkl, "rb") as fh:
        prepared = pickle.load(fh)
    for ck in checkpoints:
        est = PoseEstimator.from_checkpoint(ck, threads=1)
        errs = []
        for p in prepared:
            res = run_rows(p, {"r": (est, False, None)})
            pred, gt = res["pred"]["r"], res["gt"]
            d = np.degrees(np.angle(np.exp(1j * (yaw(pred["rotations"][:, 1]) - yaw(gt["rotations"][:, 1])))))
            d = np.abs(d[np.isfinite(pred["root"]).all(1)])
            errs.append(d)
            print(f"{ck[-28:]:28s} {p['clip'][:40]:40s} mean {d.mean():6.1f}  median {np.median(d):6.1f}  "
                  f"over 90: {np.mean(d > 90) * 100:5.1f} %")
        a = np.concatenate(errs)
        print(f"== {ck}: mean {a.mean():.1f}, median {np.median(a):.1f}, over 90: {np.mean(a > 90) * 100:.1f} %")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
