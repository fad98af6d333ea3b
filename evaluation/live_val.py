"""The validation `movin train` chooses by: cold-start rollouts through the live path.

Each validation side (the style split's and the clip split's, random bodies; never a test side)
gives ``clips`` clips, evenly spaced over its sorted list, each simulated once with its own seed
and segmented once (`evaluation.evaluate.prepare_clip`, what `movin evaluate` runs) and cut to
``frames`` 20 Hz frames. A validation builds a `model.runtime.PoseEstimator` from the weights
(ONNX Runtime, as live), runs every clip through a fresh `tracker.LiveTracker` (no previous pose
at the first frame, z at the prior's mean, no IK, no smoothing, the body scale on: the row
"no IK, no smoothing" of `movin evaluate`), and scores it with the authors' metrics
(`model.metrics`). ``score``, the mean of the two sides' MJPE, picks the checkpoint.

The prepared clips are kept in ``cache_dir`` (pickled numpy arrays), so a resumed run does not
simulate them again; they depend only on the clip list, the seed, the body and the frame count.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.metrics import group_errors

REPO = Path(__file__).resolve().parents[1]
SIDES = (("style", "val"), ("clip", "val"))
KEYS = ("joint_pos_cm", "pelvis_pos_cm", "pelvis_rot_deg", "contact_acc_pct", "jitter_ratio", "joint_rot_deg")


@dataclass(frozen=True)
class ValSegmentation:
    """What the tracker reads of a segmented frame (a `calibration.segment.Segmentation`'s fields)."""

    sampled: np.ndarray
    valid: np.ndarray
    found: bool
    reason: str = ""


def side_clips(motion_dir: Path, split: str, side: str, n: int) -> list[Path]:
    from evaluation.dataset import find_clips
    from model.splits import evaluation_clips

    clips = evaluation_clips(find_clips(motion_dir, REPO / "data"), split, side)
    if n and len(clips) > n:
        clips = [clips[i] for i in np.linspace(0, len(clips) - 1, n).round().astype(int)]
    return clips


def prepare_side(clips: list[Path], *, seed: int, frames: int, body: str, cache_dir: Path | None) -> list[dict]:
    """Each clip simulated and segmented once (`prepare_clip`, seed ``seed + i``), from the cache when there."""
    from evaluation.evaluate import prepare_clip

    key = hashlib.sha1(json.dumps([[c.name for c in clips], seed, frames, body]).encode()).hexdigest()[:12]
    path = None if cache_dir is None else Path(cache_dir) / f"live_val_{key}.pkl"
    if path is not None and path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    out = []
    for i, clip in enumerate(clips):
        p = prepare_clip(clip, seed=seed + i, max_frames=frames, body=body)
        p["segs"] = [ValSegmentation(np.asarray(s.sampled), np.asarray(s.valid), bool(s.found), str(s.reason))
                     for s in p["segs"]]
        p["clip"] = clip.name
        out.append(p)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with tmp.open("wb") as fh:
            pickle.dump(out, fh)
        tmp.replace(path)
    return out


def score_side(estimator, prepared: list[dict], *, ik: bool = False, smoothing=None) -> dict:
    """The authors' metrics of ``estimator`` over prepared clips (row "no IK, no smoothing" by default)."""
    from evaluation.evaluate import run_rows
    from model.metrics import MetricAccumulator

    acc = MetricAccumulator(fps=20.0)
    for p in prepared:
        res = run_rows(p, {"row": (estimator, ik, smoothing)})
        pred = res["pred"]["row"]
        acc.add(pred, {**res["gt"], "valid": np.isfinite(pred["root"]).all(axis=1)})
    return acc.result()


class LiveValidator:
    """``validator(model, normaliser) -> {score, style_*, clip_*}`` for `model.train.train`."""

    def __init__(self, motion_dir: Path, *, clips: int = 8, frames: int = 160, seed: int = 4242,
                 cache_dir: Path | None = None):
        self.sides = {}
        for split, side in SIDES:
            chosen = side_clips(motion_dir, split, side, clips)
            self.sides[split] = prepare_side(chosen, seed=seed + 1000 * len(self.sides), frames=frames,
                                             body="random", cache_dir=cache_dir)
        self.n_frames = sum(len(p["segs"]) for v in self.sides.values() for p in v)
        # which validation this is: scores of another (other clips, seeds or lengths) do not compare
        self.key = hashlib.sha1(json.dumps([[p["clip"] for p in v] for v in self.sides.values()]
                                           + [clips, frames, seed]).encode()).hexdigest()[:12]

    def __call__(self, model, norm) -> dict:
        from model.runtime import PoseEstimator

        est = PoseEstimator(model, norm, threads=None, backend="auto")
        out: dict[str, float] = {}
        for split, prepared in self.sides.items():
            r = score_side(est, prepared)
            out.update({f"{split}_{k}": float(r[k]) for k in KEYS if k in r})
            out.update({f"{split}_{g}_cm": v for g, v in group_errors(r).items()})
        out["score"] = float(np.mean([out[f"{s}_joint_pos_cm"] for s in self.sides]))
        return out
