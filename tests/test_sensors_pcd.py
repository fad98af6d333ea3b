"""``pcd:FOLDER``: PCD and PLY files written by Open3D decode to their points, in natural order, with
timestamps from a sidecar, from the file names, or from the frame rate; a broken file is skipped."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from formats.sources import SourceError
from sensors import open_source


def _write(path, points, ascii_=False):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii_)


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    # values exact in float32, so what Open3D stores (float32 in PCD binary) compares exactly
    return [np.round(rng.uniform(-4, 4, size=(int(rng.integers(5, 50)), 3)), 3).astype(np.float32) for _ in range(n)]


def test_folder_in_natural_order_at_the_frame_rate(tmp_path):
    frames = _frames(12)
    for k, points in enumerate(frames):  # frame_2 must come before frame_10
        _write(tmp_path / f"frame_{k}.{'ply' if k % 3 == 0 else 'pcd'}", points, ascii_=k % 2 == 0)
    (tmp_path / "notes.txt").write_text("not a frame")
    source = open_source(f"pcd:{tmp_path}#10")
    got = list(source.frames())
    assert len(got) == 12 and source.rate_hz == 10.0 and not source.live
    for frame, points in zip(got, frames):
        np.testing.assert_allclose(frame.points, points, atol=1e-6)
    assert [f.timestamp for f in got] == pytest.approx(np.arange(12) / 10.0)
    default = open_source(f"pcd:{tmp_path}")
    assert default.rate_hz == 20.0 and [f.timestamp for f in default.frames()][:2] == pytest.approx([0.0, 0.05])


def test_timestamps_from_a_sidecar(tmp_path):
    frames = _frames(3, seed=1)
    for name, points in zip(("a.pcd", "b.pcd", "c.pcd"), frames):
        _write(tmp_path / name, points)
    (tmp_path / "timestamps.csv").write_text("file,timestamp\nc.pcd,7.10\na.pcd,7.00  # first\nb.pcd,7.05\n")
    got = list(open_source(f"pcd:{tmp_path}").frames())
    assert [f.timestamp for f in got] == pytest.approx([7.0, 7.05, 7.1])
    (tmp_path / "timestamps.csv").unlink()
    (tmp_path / "timestamps.txt").write_text("100.0\n100.1\n100.2\n")
    assert [f.timestamp for f in open_source(f"pcd:{tmp_path}").frames()] == pytest.approx([100.0, 100.1, 100.2])
    (tmp_path / "timestamps.txt").write_text("100.0\n100.1\n")
    with pytest.raises(SourceError, match="2 timestamps for 3 files"):
        open_source(f"pcd:{tmp_path}")
    (tmp_path / "timestamps.txt").write_text("100.0\nsoon\n100.2\n")
    with pytest.raises(SourceError, match=r"timestamps.txt:2: expected SECONDS or FILENAME SECONDS, got 'soon'"):
        open_source(f"pcd:{tmp_path}")


def test_timestamps_from_file_names_as_bag_to_pcd_writes_them(tmp_path):
    frames = _frames(3, seed=2)
    for t, points in zip(("1700000000.100000", "1700000000.000000", "1700000000.050000"), frames):
        _write(tmp_path / f"{t}.pcd", points)
    got = list(open_source(f"pcd:{tmp_path}").frames())
    assert [f.timestamp for f in got] == pytest.approx([1700000000.0, 1700000000.05, 1700000000.1])
    np.testing.assert_allclose(got[0].points, frames[1], atol=1e-6)
    for k, points in enumerate(frames):  # frame numbers: an order, not seconds
        _write(tmp_path / f"{k:04d}.pcd", points)
    for f in tmp_path.glob("1700*.pcd"):
        f.unlink()
    assert open_source(f"pcd:{tmp_path}").rate_hz == 20.0


def test_a_broken_file_is_counted_and_skipped_and_an_empty_one_kept(tmp_path):
    frames = _frames(3, seed=3)
    _write(tmp_path / "f0.pcd", frames[0])
    (tmp_path / "f1.pcd").write_bytes(b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                                      b"COUNT 1 1 1\nWIDTH 40\nHEIGHT 1\nPOINTS 40\nDATA binary\n" + b"\x01" * 7)
    (tmp_path / "f2.pcd").write_bytes(b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                                      b"COUNT 1 1 1\nWIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\n"
                                      b"DATA ascii\n")  # a frame with no return: valid, kept (Open3D cannot write it)
    _write(tmp_path / "f3.pcd", frames[2])
    source = open_source(f"pcd:{tmp_path}")
    got = list(source.frames())
    assert [len(f.points) for f in got] == [len(frames[0]), 0, len(frames[2])]
    assert source.stats.malformed == 1 and source.stats.notes[0].startswith("f1.pcd")


def test_bad_folders(tmp_path):
    with pytest.raises(SourceError, match="no such folder"):
        open_source(f"pcd:{tmp_path / 'absent'}")
    with pytest.raises(SourceError, match=r"no \.pcd or \.ply files"):
        open_source(f"pcd:{tmp_path}")
    with pytest.raises(SourceError, match="positive number of Hz"):
        open_source(f"pcd:{tmp_path}#fast")
