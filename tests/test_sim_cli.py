"""`movin simulate`: end to end (session, ground-truth BVH, preview) and the errors bad input gets."""

from __future__ import annotations

import numpy as np
import pytest

from model.bvh import read_bvh
from server.cli import main as movin
from sim.assets import demo_clip_path
from sim.cli import cmd_simulate
from sim.session import load_session


def test_simulate_end_to_end(tmp_path, capsys):
    out, gt, png = tmp_path / "s.npz", tmp_path / "gt.bvh", tmp_path / "frame.png"
    rc = movin(["simulate", str(demo_clip_path("wave")), "-o", str(out), "--seed", "4", "--empty-frames", "5",
                "--body", "random", "--sensor-height", "1.3", "--distance", "3.5", "--gt-bvh", str(gt),
                "--preview", str(png), "--preview-frame", "40"])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "simulated 86 frames (5 empty + 81 of the clip, 20 Hz)" in text and "wrote" in text
    s = load_session(out)
    assert int(s["empty_frames"]) == 5 and len(s["frame_offsets"]) == 87
    assert s["T_world_sensor"][1, 3] == pytest.approx(1.3)
    mount_xz = s["T_world_sensor"][[0, 2], 3]
    aim = np.nanmean(s["gt_root_positions"][:, [0, 2]], axis=0)
    assert np.linalg.norm(mount_xz - aim) == pytest.approx(3.5, abs=1e-6)
    # the ground-truth BVH is the motion simulated, on the body simulated, at 20 Hz
    m = read_bvh(gt)
    assert m.n_frames == 81 and m.frame_time == pytest.approx(0.05)
    np.testing.assert_allclose(m.global_positions(), s["gt_joint_positions"][5:], atol=1e-4)
    # the preview is a real picture: a PNG of a reasonable size, not blank
    import matplotlib.image as mpimg

    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(png)
    assert img.shape[0] > 500 and img.shape[1] > 800
    red = (img[..., 0] > 0.8) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)
    assert red.sum() > 200  # the performer's returns are drawn in red


def test_preview_of_an_empty_frame_and_default_frame(tmp_path, capsys):
    png = tmp_path / "empty.png"
    assert cmd_simulate([str(demo_clip_path("wave")), "--empty-frames", "3", "--preview", str(png),
                         "--preview-frame", "1"]) == 0
    assert png.is_file()
    assert "wrote" in capsys.readouterr().out
    assert cmd_simulate([str(demo_clip_path("wave")), "--preview", str(tmp_path / "mid.png")]) == 0
    assert "(frame 40)" in capsys.readouterr().out  # the clip's middle frame by default


@pytest.mark.parametrize(
    "args, message",
    [
        (["{clip}", "-o", "{tmp}/s.session"], "the file name must end in .npz"),
        (["{clip}", "-o", "{tmp}/missing/s.npz"], "does not exist"),
        (["{clip}"], "nothing to write"),
        (["{tmp}/nope.bvh", "-o", "{tmp}/s.npz"], "no BVH clip at"),
        (["{clip}", "-o", "{tmp}/s.npz", "--distance", "0"], "distance must be in [0.5, 10.8], got 0.0"),
        (["{clip}", "-o", "{tmp}/s.npz", "--sensor-height", "nan"], "sensor_height must be in"),
        (["{clip}", "-o", "{tmp}/s.npz", "--empty-frames", "-2"], "empty_frames must be a non-negative integer"),
        (["{clip}", "--preview", "{tmp}/p.png", "--preview-frame", "500"], "--preview-frame 500 out of range"),
        (["{clip}", "-o", "{tmp}/s.npz", "--dropout", "1"], "dropout must be a probability"),
        (["{bad}", "-o", "{tmp}/s.npz"], "bad.bvh:"),
    ],
)
def test_bad_input_gets_a_clear_error(tmp_path, capsys, args, message):
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT joint_Root\n{\n  OFFSET 0 0\n")  # truncated
    fill = {"clip": str(demo_clip_path("wave")), "tmp": str(tmp_path), "bad": str(bad)}
    rc = cmd_simulate([a.format(**fill) for a in args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("movin simulate: error: ") and message in err, err


def test_unknown_choice_is_argparse_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        cmd_simulate([str(demo_clip_path("wave")), "--body", "tall"])
    assert e.value.code == 2
    assert "argument --body: 'tall': expected original, random, mesh, mesh-test or mesh:" in capsys.readouterr().err
