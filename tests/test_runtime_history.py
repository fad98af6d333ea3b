"""The point history at fixed times back (0, 0.25, 0.5, 0.75, 1.0 s) whatever the sensor's rate."""

import numpy as np
import pytest
import torch

from model.config import G_DIM, LOCAL_JOINTS, X_DIM, MovinConfig
from model.cvae import MovinCVAE
from model.features import Normaliser
from model.runtime import PoseEstimator

PAPER_SECONDS = (0.0, 0.25, 0.5, 0.75, 1.0)


@pytest.fixture(scope="module")
def model_and_norm():
    torch.manual_seed(0)
    model = MovinCVAE(MovinConfig())
    norm = Normaliser(np.zeros(G_DIM), np.ones(G_DIM), np.zeros((len(LOCAL_JOINTS), X_DIM)),
                      np.ones((len(LOCAL_JOINTS), X_DIM)))
    return model, norm


def _frames(n, seed=3):
    rng = np.random.default_rng(seed)
    for k in range(n):
        pts = (rng.normal(size=(256, 3)) * 0.3 + [0.02 * k, 1, 3]).astype(np.float32)
        yield pts, np.arange(256) < 150 + (k % 50)


def _expected_back(k: int, rate: float) -> list[int]:
    """Frames back for frame k at `rate`: the newest frame at or before t - s, else frame 0."""
    return [k - max(0, int(np.floor(k - s * rate + 1e-9))) for s in PAPER_SECONDS]


def test_the_history_is_the_papers_seconds(model_and_norm):
    est = PoseEstimator(*model_and_norm, backend="eager")
    assert est.history_seconds == PAPER_SECONDS


@pytest.mark.parametrize("rate, back", [(10.0, [0, 3, 5, 8, 10]), (20.0, [0, 5, 10, 15, 20]),
                                        (30.0, [0, 8, 15, 23, 30])])
def test_history_frames_at_10_20_30_hz(model_and_norm, rate, back):
    """At 20 Hz the frames t-5 ... t-20 as before; at 10 and 30 Hz the newest frame at or before
    each time back (0.25 s at 30 Hz is 7.5 frames: frame t-8)."""
    est = PoseEstimator(*model_and_norm, backend="eager")
    n = int(1.5 * rate) + 1
    for k, (pts, valid) in enumerate(_frames(n)):
        t = k / rate
        est.step(pts, valid, timestamp=t)
        chosen_back = [int(round((t - h) * rate)) for h in est.history_times]
        assert chosen_back == _expected_back(k, rate), (rate, k)
    assert chosen_back == back  # once the stream is older than 1 s
    assert all(h <= t - s + 1e-9 for h, s in zip(est.history_times, PAPER_SECONDS, strict=True))


def test_at_20_hz_timestamps_give_the_frame_count_poses(model_and_norm):
    """Steps without timestamps (counted at 20 Hz, the old rule) and with the sensor's 20 Hz
    timestamps, exact or jittered by a millisecond, give identical poses."""
    plain = PoseEstimator(*model_and_norm, backend="eager")
    timed = PoseEstimator(*model_and_norm, backend="eager")
    jittered = PoseEstimator(*model_and_norm, backend="eager")
    jitter = np.random.default_rng(1).uniform(-1e-3, 1e-3, size=30)
    for k, (pts, valid) in enumerate(_frames(30)):
        a = plain.step(pts, valid)
        b = timed.step(pts, valid, timestamp=100.0 + k / 20)
        c = jittered.step(pts, valid, timestamp=100.0 + k / 20 + jitter[k])
        assert [round((k / 20 - h) * 20) for h in plain.history_times] == [min(k, d) for d in (0, 5, 10, 15, 20)]
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.rotations, b.rotations)
        np.testing.assert_array_equal(a.positions, c.positions)


def test_a_timestamp_going_back_starts_the_history_over(model_and_norm):
    est = PoseEstimator(*model_and_norm, backend="eager")
    frames = list(_frames(12))
    for k, (pts, valid) in enumerate(frames[:10]):
        est.step(pts, valid, timestamp=k / 10)
    est.step(*frames[10], timestamp=0.0)  # a replay looping back to its start
    assert est.history_times == (0.0,) * 5
    with pytest.raises(ValueError, match="timestamp must be a finite"):
        est.step(*frames[11], timestamp=float("nan"))
