"""Per-beam and voxel background models on synthetic rooms with a known foreground."""

import numpy as np
import pytest

from calibration import synthetic as sy
from calibration.background import BeamBackground, VoxelBackground
from calibration.errors import CalibrationError
from calibration.store import background_from_arrays
from model.sensor import SensorSpec

SPEC = SensorSpec()
ROOM = sy.Room(
    furniture=(sy.Box((0.8, 0.0, 2.2), (2.2, 0.74, 3.4)), sy.Box((-3.2, 0.0, 2.5), (-2.4, 1.9, 3.2))),
    props=(sy.Ellipsoid((-1.5, 0.9, 4.5), (0.15, 0.9, 0.15)),),  # a coat stand: static, background
)
T = sy.sensor_transform(1.2, np.deg2rad(-8.0), np.deg2rad(2.0))


@pytest.fixture(scope="module")
def empty_frames():
    rng = np.random.default_rng(0)
    return [sy.render(SPEC, T, ROOM, rng=rng, dropout=0.02)[0] for _ in range(15)]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(1)
    return [sy.render(SPEC, T, ROOM, [sy.person(0.3, z, phase=z)], rng=rng) for z in (2.0, 3.0, 4.0, 5.0)]


def naive_beam_mask(bg: BeamBackground, s_points: np.ndarray) -> np.ndarray:
    """One point at a time, straight from the definition."""
    az_step = np.deg2rad(SPEC.h_fov_deg) / SPEC.cols
    el_step = np.deg2rad(SPEC.v_fov_deg) / SPEC.rows
    out = np.zeros(len(s_points), dtype=bool)
    for i, (x, y, z) in enumerate(s_points.astype(np.float64)):
        az, el = np.arctan2(y, x), np.arctan2(z, np.hypot(x, y))
        col = int(np.floor(az / az_step + SPEC.cols / 2))
        row = int(np.floor(SPEC.rows / 2 - el / el_step))
        if not (0 <= col < SPEC.cols and 0 <= row < SPEC.rows):
            continue
        b = row * SPEC.cols + col
        r_bg = float(bg.range[b])
        if not np.isfinite(r_bg):
            out[i] = True
            continue
        margin = bg.margin + bg.slope * r_bg + bg.spread_k * float(bg.spread[b])
        out[i] = np.sqrt(x * x + y * y + z * z) < r_bg - margin
    return out


def test_beam_background_agrees_with_naive(empty_frames, scene):
    bg = BeamBackground(SPEC).fit(empty_frames)
    points, _ = scene[1]
    pick = np.random.default_rng(2).choice(len(points), 1500, replace=False)
    np.testing.assert_array_equal(bg.foreground_mask(points[pick]), naive_beam_mask(bg, points[pick]))


@pytest.mark.parametrize("model", ["beam", "voxel"])
def test_background_separates_person(empty_frames, scene, model):
    bg = (BeamBackground(SPEC) if model == "beam" else VoxelBackground()).fit(empty_frames)
    for points, truth in scene:
        mask = bg.foreground_mask(points)
        precision = (mask & truth).sum() / max(mask.sum(), 1)
        recall = (mask & truth).sum() / truth.sum()
        assert precision > 0.97, (model, precision)
        assert recall > 0.95, (model, recall)


def test_empty_room_is_all_background(empty_frames):
    bg = BeamBackground(SPEC).fit(empty_frames[:10])
    for points in empty_frames[10:]:
        assert bg.foreground_mask(points).mean() < 0.003


def test_margin_grows_with_range():
    bg = BeamBackground(SPEC, margin=0.05, slope=0.02, spread_k=0.0)
    # One beam straight ahead, background at 2 m and 8 m on two beams.
    s_dirs = SPEC.beam_directions()
    near, far = SPEC.n_beams // 2 + 10, SPEC.n_beams // 2 + 20
    frame = np.stack([s_dirs[near] * 2.0, s_dirs[far] * 8.0])
    bg.fit([frame])
    # 12 cm in front: foreground at 2 m (margin 9 cm), background at 8 m (margin 21 cm).
    probe = np.stack([s_dirs[near] * 1.88, s_dirs[far] * 7.88, s_dirs[far] * 7.75])
    np.testing.assert_array_equal(bg.foreground_mask(probe), [True, False, True])


def test_beam_never_hit_is_foreground_and_outside_grid_is_not():
    s_dirs = SPEC.beam_directions()
    bg = BeamBackground(SPEC).fit([s_dirs[:100] * 3.0])
    behind = np.array([[-1.0, 0.0, 0.0]])
    probe = np.concatenate([s_dirs[[5, 500]] * 2.0, behind])
    np.testing.assert_array_equal(bg.foreground_mask(probe), [True, True, False])
    assert np.isinf(bg.range[500])


def test_edge_beam_keeps_the_nearer_surface():
    s_dirs = SPEC.beam_directions()
    b = 1234
    frames = [s_dirs[[b]] * (1.5 if i % 3 == 0 else 4.0) for i in range(12)]
    bg = BeamBackground(SPEC, quantile=0.05).fit(frames)
    assert bg.range[b] == pytest.approx(1.5, abs=1e-5)
    assert not bg.foreground_mask(s_dirs[[b]] * 1.5)[0]


def test_nan_inf_zero_rows_are_not_foreground(empty_frames):
    for bg in (BeamBackground(SPEC).fit(empty_frames), VoxelBackground().fit(empty_frames)):
        probe = np.array([[np.nan, 0, 0], [np.inf, 1, 1], [0.0, 0.0, 0.0], [2.0, 0.0, 0.3]])
        with np.errstate(invalid="raise"):
            mask = bg.foreground_mask(probe)
        assert mask.tolist()[:3] == [False, False, False]


def test_fit_ignores_nan_rows(empty_frames):
    dirty = [f.copy() for f in empty_frames[:5]]
    for f in dirty:
        f[::5] = np.nan
    bg = BeamBackground(SPEC).fit(dirty)
    assert np.isfinite(bg.range).mean() > 0.95


@pytest.mark.parametrize("model", ["beam", "voxel"])
def test_arrays_round_trip(empty_frames, scene, model):
    bg = (BeamBackground(SPEC, margin=0.07) if model == "beam" else VoxelBackground(margin=0.12)).fit(empty_frames)
    again = background_from_arrays({k: np.array(v) for k, v in bg.to_arrays().items()}, SPEC)
    assert type(again) is type(bg) and again.margin == bg.margin
    points, _ = scene[0]
    np.testing.assert_array_equal(again.foreground_mask(points), bg.foreground_mask(points))


def test_bad_arrays_are_clear_errors(empty_frames):
    arrays = BeamBackground(SPEC).fit(empty_frames).to_arrays()
    with pytest.raises(CalibrationError, match="'range' has shape"):
        background_from_arrays({**arrays, "range": arrays["range"][:10]}, SPEC)
    with pytest.raises(CalibrationError, match="grid"):
        background_from_arrays(arrays, SensorSpec(rows=32))
    with pytest.raises(CalibrationError, match="missing arrays"):
        background_from_arrays({"kind": np.array("beam")}, SPEC)
    with pytest.raises(CalibrationError, match="unknown background kind"):
        background_from_arrays({"kind": np.array("octree")}, SPEC)


def test_bad_fit_input():
    with pytest.raises(CalibrationError, match="no empty frames"):
        BeamBackground(SPEC).fit([])
    with pytest.raises(CalibrationError, match="no returns"):
        BeamBackground(SPEC).fit([np.full((10, 3), np.nan)])
    with pytest.raises(CalibrationError, match="shape"):
        VoxelBackground().fit([np.zeros((4, 4))])
    with pytest.raises(CalibrationError, match="before fit"):
        BeamBackground(SPEC).foreground_mask(np.zeros((1, 3)))
