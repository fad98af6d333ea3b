"""The dataset builder and `movin infer` on the committed demo clip (no shared data needed)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from evaluation.dataset import build_sequence
from model.config import MovinConfig
from model.features import decode_pose

ASSETS = Path(__file__).resolve().parents[1] / "sim" / "assets"
CLIP = ASSETS / "dataset-1_walk_normal_001.bvh"


@pytest.fixture(scope="module")
def short_clip(tmp_path_factory):
    from model.bvh import read_bvh, write_bvh

    path = tmp_path_factory.mktemp("clip") / "short.bvh"
    write_bvh(path, read_bvh(CLIP, fps=20).slice(0, 40))
    return path


def test_build_sequence_features_match_ground_truth(short_clip):
    seq = build_sequence(short_clip, seed=3, body="original", cfg=MovinConfig())
    F = len(seq["g"])
    assert F == 40 and seq["points"].shape == (F, 256, 3) and seq["g1"].shape == (F, 64, 16)
    assert seq["present"].mean() > 0.9  # the person is found in nearly every frame
    # The pelvis sits inside the observed cloud: its horizontal offset from the centroid is small.
    assert np.median(np.linalg.norm(seq["g"][:, [0, 2]], axis=1)) < 0.25
    # Features decode back to a standing person on the floor.
    pose = decode_pose(__import__("model.skeleton", fromlist=["x"]).bandai_skeleton().with_offsets(seq["offsets"]),
                       seq["g"][10], seq["x"][10], seq["centroids"][10])
    assert 0.8 < pose["root_position"][1] < 1.1
    assert pose["positions"][:, 1].min() > -0.05


@pytest.mark.parametrize("profile", ["vlp16", "mid360"])
def test_build_sequence_through_another_sensor_profile(short_clip, profile):
    """A training session seen by another scan pattern, at the cache's 20 Hz, calibrated with the
    spherical background: the person is still found and the same pose features come out."""
    from evaluation.dataset import training_profile

    assert training_profile(profile).rate_hz == 20.0
    mlx = build_sequence(short_clip, seed=3, body="original", cfg=MovinConfig())
    seq = build_sequence(short_clip, seed=3, body="original", cfg=MovinConfig(), profile=profile)
    assert str(seq["sensor_profile"]) == profile and str(mlx["sensor_profile"]) == "mlx"
    assert len(seq["g"]) == 40 and seq["present"].mean() > 0.9
    assert not np.array_equal(seq["points"], mlx["points"])  # another pattern's points
    # the same motion, the same sensor placement draw: the targets agree up to the calibration
    assert np.abs(seq["x"] - mlx["x"]).max() < 0.05


def test_dataset_profiles_option_names_what_is_wrong():
    from evaluation.dataset import parse_profiles
    from formats.profiles import PROFILES

    assert parse_profiles("all") == list(PROFILES)
    assert parse_profiles("mlx, vlp16") == ["mlx", "vlp16"]
    with pytest.raises(SystemExit, match=r"--profiles takes names from .*\(unknown: lidar9\)"):
        parse_profiles("mlx,lidar9")


def test_infer_writes_one_frame_per_input_frame(short_clip, tmp_path):
    from model.bvh import read_bvh
    from model.cvae import MovinCVAE
    from model.features import Normaliser
    from model.train import save_checkpoint
    from server.cli import main

    session = tmp_path / "s.npz"
    assert main(["simulate", str(short_clip), "-o", str(session), "--empty-frames", "10", "--seed", "2"]) == 0
    torch.manual_seed(0)
    ck = tmp_path / "random.pt"
    norm = Normaliser(np.zeros(17), np.ones(17), np.zeros((20, 15)), np.ones((20, 15)))
    save_checkpoint(ck, MovinCVAE(MovinConfig()), norm, {})
    out = tmp_path / "m.bvh"
    assert main(["infer", str(session), "-o", str(out), "--checkpoint", str(ck)]) == 0
    m = read_bvh(out)
    assert m.skeleton.names[1] == "Hips" and m.frame_time == pytest.approx(0.05)
    with np.load(session) as d:
        n_clip = len(d["timestamps"]) - int(d["empty_frames"])
    assert n_clip - 3 <= m.n_frames <= n_clip  # from the first frame with a person on
    with pytest.raises(ValueError, match="missing.npz.*no such file"):
        main(["infer", str(tmp_path / "missing.npz"), "-o", str(out), "--checkpoint", str(ck)])


def test_bench_reports_back_to_back_and_paced_stages(tmp_path, capsys):
    """`movin bench` times every stage back to back and at the sensor's pace, as JSON."""
    import json
    import time

    from server.cli import main

    out = tmp_path / "bench.json"
    t0 = time.perf_counter()
    assert main(["bench", "--frames", "12", "--rate", "40", "--json", str(out)]) == 0
    elapsed = time.perf_counter() - t0
    report = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == report
    assert report["machine"]["model_backend"] == "onnx" and report["frames"] == 12
    for stages in (report["stages_ms"], report["paced"]["stages_ms"]):
        whole = stages["whole_frame"]
        assert set(stages) >= {"calibration_apply", "model", "smoothing", "ik", "whole_frame"}
        assert 0 < whole["p50"] <= whole["p90"] <= whole["p99"]
    assert report["paced"]["rate_hz"] == 40
    assert elapsed > 31 / 40  # the paced run really waited for 32 frames at 40 Hz


def test_evaluate_scores_every_row_on_a_clip(short_clip, tmp_path, capsys):
    """`movin evaluate --bvh`: the model's rows and the baseline's, beside the paper's, as JSON and a plot."""
    import json

    from server.cli import main

    out, plot = tmp_path / "eval.json", tmp_path / "per_joint.png"
    assert main(["evaluate", "--bvh", str(short_clip), "--json", str(out), "--plot", str(plot)]) == 0
    table = capsys.readouterr().out
    assert "MOVIN (paper, Table 2)" in table and "non-learned baseline" in table
    doc = json.loads(out.read_text())
    assert doc["clips"] == [short_clip.name]
    rows = doc["rows"]
    assert set(rows) == {"MOVIN (ours)", "MOVIN (ours), no IK", "MOVIN (ours), no IK, no smoothing",
                         "MOVIN (ours), no body scale", "non-learned baseline"}
    for row in rows.values():
        assert row["frames_total"] == 40 and row["n_frames"] + row["frames_without_pose"] == 40
        for key in ("joint_pos_cm", "joint_rot_deg", "pelvis_pos_cm", "pelvis_rot_deg", "jitter_ratio",
                    "contact_acc_pct", "foot_slide_cm"):
            assert np.isfinite(row[key]), key
        assert len(row["per_joint"]["pos_cm"]) == len(row["per_joint"]["names"]) == 20
    # smoothing lowers the jitter; IK changes only the legs, so pelvis errors are the same without it
    assert rows["MOVIN (ours), no IK"]["jitter"] < rows["MOVIN (ours), no IK, no smoothing"]["jitter"]
    assert rows["MOVIN (ours)"]["pelvis_pos_cm"] == rows["MOVIN (ours), no IK"]["pelvis_pos_cm"]
    assert plot.stat().st_size > 10_000
