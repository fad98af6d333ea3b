"""``movin calibrate`` and ``movin segment``: calibration and segmentation of a recorded session.

    movin calibrate session.npz -o calibration.json [--frames a:b] [--ground-frames a:b]
    movin segment session.npz --calibration calibration.json -o seg.npz

Sessions are ``movin simulate`` output (docs/session-format.md): ``points`` (P, 3) sensor frame,
``frame_offsets`` (F+1,), and optionally ``empty_frames``, ``sensor`` (JSON), the simulator's
``foreground`` (P,) truth and ``T_world_sensor``.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from calibration.policy import BACKGROUND_KINDS, calibrate_session
from calibration.segment import SegmentConfig, Segmenter
from calibration.store import Calibration, atomic_write
from model.sensor import SensorSpec


class Session:
    """The parts of a session file calibration uses (``formats.session_file.SessionFile`` checks them)."""

    def __init__(self, path: str | Path):
        from formats.session_file import SessionFile, SessionFileError

        try:
            sf = SessionFile.load(path)
        except SessionFileError as e:
            raise CalibrationError(str(e)) from None
        self.file = sf
        self.points = sf.points  # (P, 3) sensor frame
        self.offsets = sf.offsets  # (F+1,)
        self.foreground = sf.foreground
        self.empty_frames = sf.empty_frames
        self.sensor = sf.sensor or SensorSpec()
        self.T_world_sensor = sf.T_world_sensor
        self.floor_y = float(sf["floor_y"]) if "floor_y" in sf else 0.0

    @property
    def n_frames(self) -> int:
        return self.file.n_frames

    def frame(self, i: int) -> np.ndarray:
        return self.file.frame(i)

    def frame_slice(self, i: int) -> slice:
        return self.file.frame_slice(i)


def parse_frames(text: str | None, n_frames: int, default: range | None = None) -> range:
    """``a:b`` (Python slice, either side optional) -> range of frame indices."""
    if text is None:
        if default is None or len(default) == 0:
            raise CalibrationError("the session has no empty frames: pass --frames a:b")
        return default
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0] else 0
        stop = int(parts[1]) if parts[1] else n_frames
    except ValueError:
        raise CalibrationError(f"--frames {text!r} is not of the form a:b") from None
    frames = range(n_frames)[start:stop]
    if len(frames) == 0:
        raise CalibrationError(f"--frames {text!r} selects no frames of the session's {n_frames}")
    return frames


def true_floor(session: Session) -> tuple[np.ndarray, float] | None:
    """(floor normal (3,) in the sensor frame, sensor height above ``floor_y``) from the simulator's
    truth (its world is the clip's: y up, floor at ``floor_y``)."""
    if session.T_world_sensor is None:
        return None
    T = session.T_world_sensor
    return T[:3, :3].T @ np.array([0.0, 1.0, 0.0]), float(T[1, 3] - session.floor_y)


def cmd_calibrate(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="movin calibrate", description="Ground plane and empty-room background from a session."
    )
    parser.add_argument("session", help="session .npz (movin simulate output or a recording)")
    parser.add_argument("-o", "--output", required=True, help="calibration .json to write")
    parser.add_argument("--frames", help="empty frames a:b for the background (default: the session's empty frames)")
    parser.add_argument("--ground-frames", help="frames a:b for the ground plane (default: --frames)")
    parser.add_argument("--background", choices=BACKGROUND_KINDS, default="auto",
                        help="background model (calibration.policy; auto: per beam for a grid, spherical bins "
                        "otherwise, from the session's sensor profile)")
    parser.add_argument("--sensor-id", default="lidar0")
    parser.add_argument("--distance-threshold", type=float, default=0.03, help="RANSAC inlier distance, m")
    args = parser.parse_args(argv)
    try:
        session = Session(args.session)
        frames = parse_frames(args.frames, session.n_frames, range(session.empty_frames))
        ground_frames = parse_frames(args.ground_frames, session.n_frames, frames)
        calibration = calibrate_session(
            [session.frame(i) for i in frames], session.file, ground_frames=[session.frame(i) for i in ground_frames],
            kind=args.background, sensor_id=args.sensor_id, distance_threshold=args.distance_threshold,
        )
        calibration.save(args.output)
    except CalibrationError as e:
        print(f"movin calibrate: {e}", file=sys.stderr)
        return 1
    g = calibration.ground
    print(
        f"floor: height {g.height:.3f} m, pitch {np.rad2deg(g.pitch):+.2f}°, roll {np.rad2deg(g.roll):+.2f}°, "
        f"{g.n_inliers} inliers, rms {g.rms * 100:.2f} cm (frames {ground_frames.start}:{ground_frames.stop})"
    )
    truth = true_floor(session)
    if truth is not None:
        normal, height = truth
        angle = np.rad2deg(np.arccos(np.clip(normal @ g.plane[:3], -1.0, 1.0)))
        print(f"vs simulator truth: normal error {angle:.3f}°, height error {(g.height - height) * 100:+.2f} cm")
    kind = calibration.parameters.get("background", {}).get("kind", args.background)
    print(f"background: {kind} model from {len(frames)} frames ({frames.start}:{frames.stop})")
    print(f"wrote {args.output}")
    return 0


def segment_session(session: Session, calibration: Calibration, config: SegmentConfig | None = None):
    """Run the segmenter over every frame. Returns a dict of arrays (see ``cmd_segment``)."""
    segmenter = Segmenter(calibration, config)
    n = segmenter.config.n_points
    foreground = np.zeros(len(session.points), dtype=bool)
    sampled = np.zeros((session.n_frames, n, 3), dtype=np.float32)
    valid = np.zeros((session.n_frames, n), dtype=bool)
    found = np.zeros(session.n_frames, dtype=bool)
    reasons = []
    times = np.zeros(session.n_frames)
    for i in range(session.n_frames):
        start = time.perf_counter()
        result = segmenter.apply(session.frame(i))
        times[i] = time.perf_counter() - start
        foreground[session.frame_slice(i)] = result.foreground
        sampled[i], valid[i], found[i] = result.sampled, result.valid, result.found
        reasons.append(result.reason)
    return {
        "foreground": foreground,
        "sampled": sampled,
        "valid": valid,
        "found": found,
        "reason": np.array(reasons, dtype=str),
        "frame_offsets": session.offsets,
        "T_world_sensor": np.asarray(calibration.T_world_sensor),
        "seconds": times,
    }


def precision_recall(predicted: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = int((predicted & truth).sum())
    precision = tp / max(int(predicted.sum()), 1)
    recall = tp / max(int(truth.sum()), 1)
    return precision, recall


def cmd_segment(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="movin segment", description="Segment the person in every frame.")
    parser.add_argument("session", help="session .npz")
    parser.add_argument("--calibration", required=True, help="calibration .json (movin calibrate)")
    parser.add_argument("-o", "--output", required=True, help="segmentation .npz to write")
    args = parser.parse_args(argv)
    try:
        session = Session(args.session)
        calibration = Calibration.load(args.calibration)
        result = segment_session(session, calibration)
    except CalibrationError as e:
        print(f"movin segment: {e}", file=sys.stderr)
        return 1
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **result)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(Path(args.output), buffer.getvalue())
    ms = result["seconds"] * 1e3
    print(
        f"{session.n_frames} frames, person found in {int(result['found'].sum())}, "
        f"{int(result['foreground'].sum())} person returns; {np.median(ms):.2f} ms/frame median, "
        f"{np.percentile(ms, 99):.2f} ms p99"
    )
    if session.foreground is not None:
        precision, recall = precision_recall(result["foreground"], session.foreground)
        print(f"vs simulator truth: precision {precision * 100:.2f}%, recall {recall * 100:.2f}%")
    names, counts = np.unique(result["reason"][~result["found"]], return_counts=True)
    reasons = {str(r): int(c) for r, c in zip(names, counts, strict=True)}
    if reasons:
        print("frames without a person: " + json.dumps(reasons))
    print(f"wrote {args.output}")
    return 0
