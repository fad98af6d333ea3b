"""``movin infer ros:BAG -o out.bvh`` on a bag made from a simulated session gives the same BVH, byte
for byte, as ``movin infer`` on that session (ROS 1 and ROS 2 MCAP bags); ``sim:`` and ``pcd:`` go
through ``movin infer`` too. Runs the shipped model: ``pytest -m slow tests/test_sensors_infer.py``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.cli import main as movin

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT / "sim" / "assets" / "dataset-1_byebye_normal_001.bvh"
EMPTY = 10


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, Path]:
    """A simulated session and the BVH `movin infer` makes of it."""
    tmp = tmp_path_factory.mktemp("infer")
    assert movin(["simulate", str(CLIP), "-o", str(tmp / "s.npz"), "--empty-frames", str(EMPTY)]) == 0
    assert movin(["infer", str(tmp / "s.npz"), "-o", str(tmp / "ref.bvh")]) == 0
    return tmp / "s.npz", tmp / "ref.bvh"


def _frames(path: Path) -> tuple[list[np.ndarray], np.ndarray]:
    with np.load(path) as d:
        off = d["frame_offsets"]
        return [d["points"][off[i]:off[i + 1]] for i in range(len(off) - 1)], d["timestamps"]


@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_infer_on_a_bag_of_a_session_gives_the_sessions_bvh(session, tmp_path, storage, capsys):
    pytest.importorskip("rosbags", reason="rosbags is not installed (pip install -e '.[ros]')")
    from sensors.ros import write_bag

    npz, ref = session
    frames, stamps = _frames(npz)
    bag = write_bag(tmp_path / ("s.bag" if storage == "ros1" else "s"), frames, 1.7e9 + stamps, storage=storage)
    out = tmp_path / "out.bvh"
    assert movin(["infer", f"ros:{bag}", "--empty-frames", str(EMPTY), "-o", str(out)]) == 0
    assert f"frames from input frame {EMPTY}" in capsys.readouterr().out
    assert out.read_bytes() == ref.read_bytes()


def test_infer_on_sim_and_pcd_sources(session, tmp_path, capsys):
    import open3d as o3d

    npz, ref = session
    frames, _ = _frames(npz)
    folder = tmp_path / "clouds"
    folder.mkdir()
    for k, points in enumerate(frames):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        o3d.io.write_point_cloud(str(folder / f"{k:04d}.pcd"), cloud)  # binary PCD: float32, exact
    out = tmp_path / "pcd.bvh"
    assert movin(["infer", f"pcd:{folder}", "--empty-frames", str(EMPTY), "-o", str(out)]) == 0
    assert out.read_bytes() == ref.read_bytes()
    sim = tmp_path / "sim.bvh"
    assert movin(["infer", f"sim:{CLIP}", "-o", str(sim)]) == 0  # plays the clip once, after 20 empty frames
    assert "frames from input frame 20" in capsys.readouterr().out
    assert sim.stat().st_size > 1000
    with pytest.raises(ValueError, match="no such bag"):
        movin(["infer", "ros:absent.bag", "-o", str(out)])
