"""sim.people: several performers on a layout's paths, each their own body; the CLI's files."""

from __future__ import annotations

import numpy as np
import pytest

from formats.session_file import SessionFile
from model.bvh import read_bvh
from sim.assets import demo_clip_path
from sim.people import PeopleRig, gt_bvh_paths, on_path, people_session_arrays


@pytest.fixture(scope="module")
def clips():
    return [read_bvh(demo_clip_path(name), fps=20).slice(0, 60) for name in ("walk", "wave")]


def test_each_clip_follows_its_path_on_the_floor(clips):
    moved = on_path(clips[0], (-1.0, 3.0), (1.0, 4.0))
    root = moved.l_translations[:, 1]
    assert root[0, [0, 2]] == pytest.approx([-1.0, 3.0], abs=0.2) and root[-1, [0, 2]] == pytest.approx([1.0, 4.0],
                                                                                                        abs=0.2)
    names = list(moved.skeleton.names)
    feet = moved.global_positions()[:, [names.index(n) for n in ("Toes_L", "Toes_R")], 1]  # (F, 2)
    assert np.percentile(feet.min(axis=1), 5) == pytest.approx(0.0, abs=0.08)  # the floor at y = 0


def test_crossing_hides_one_behind_the_other_and_labels_every_return(clips):
    rig = PeopleRig(clips, layout="behind", empty_frames=3, seed=1, room="floor")
    session = people_session_arrays(rig)
    sf = SessionFile(session)
    assert sf.people == 2 and session["people_gt_joint_positions"].shape == (2, sf.n_frames, 22, 3)
    assert np.isnan(session["people_gt_root_positions"][:, :3]).all()
    person = session["person"]
    seen = np.array([[np.count_nonzero(person[sf.frame_slice(k)] == i + 1) for i in (0, 1)]
                     for k in range(sf.n_frames)])
    assert (seen[:3] == 0).all() and (seen[3:, 0] > 100).all()  # the near one is always in view
    mid = 3 + rig.n_clip_frames // 2
    assert seen[mid, 1] < 0.3 * seen[4, 1]  # the far one is hidden behind the near one mid-take
    np.testing.assert_array_equal(session["foreground"], person > 0)
    # the first performer's ground truth is the one-person keys'
    np.testing.assert_array_equal(session["gt_joint_positions"], session["people_gt_joint_positions"][0])


def test_alone_is_the_same_take_without_the_others(clips):
    both = people_session_arrays(PeopleRig(clips, layout="behind", seed=2, room="floor"))
    alone = people_session_arrays(PeopleRig(clips, layout="behind", seed=2, room="floor", only=1))
    assert not (alone["person"] == 1).any()
    np.testing.assert_array_equal(both["people_gt_joint_positions"], alone["people_gt_joint_positions"])
    np.testing.assert_array_equal(both["T_world_sensor"], alone["T_world_sensor"])


def test_gt_bvh_names():
    assert [p.name for p in gt_bvh_paths("out/G.bvh", 1)] == ["G.bvh"]
    assert [p.name for p in gt_bvh_paths("out/G.bvh", 3)] == ["G.p1.bvh", "G.p2.bvh", "G.p3.bvh"]


def test_simulate_cli_with_two_clips_writes_one_gt_per_performer(tmp_path, capsys):
    from sim.cli import cmd_simulate

    walk, wave = str(demo_clip_path("walk")), str(demo_clip_path("wave"))
    rc = cmd_simulate([walk, wave, "--layout", "meet", "--room", "floor", "--empty-frames", "2",
                       "-o", str(tmp_path / "s.npz"), "--gt-bvh", str(tmp_path / "G.bvh"), "--body", "original",
                       "--body", "random"])
    assert rc == 0, capsys.readouterr().err
    sf = SessionFile.load(tmp_path / "s.npz")
    assert sf.people == 2
    g1, g2 = read_bvh(tmp_path / "G.p1.bvh"), read_bvh(tmp_path / "G.p2.bvh")
    assert g1.n_frames == g2.n_frames == sf.n_frames - 2
    # each on their own body: the random one's bones differ from the clip's own
    assert not np.allclose(g1.skeleton.offsets, g2.skeleton.offsets)
    assert cmd_simulate([walk, wave, wave, walk, "-o", str(tmp_path / "x.npz")]) == 2
    assert "at most 3" in capsys.readouterr().err


def test_infer_with_max_people_writes_each_person(tmp_path, clips):
    """`movin infer --max-people 2` on a two-performer session: one BVH per person from their first
    pose to their last, the JSON's people per frame; every pose near its performer's pelvis."""
    import json

    from evaluation.infer import cmd_infer

    rig = PeopleRig([c.slice(0, 30) for c in clips], layout="meet", empty_frames=10, seed=3, room="floor")
    session = people_session_arrays(rig)
    path = SessionFile(session).save(tmp_path / "two.npz")
    out = tmp_path / "out.bvh"
    assert cmd_infer([str(path), "-o", str(out), "--max-people", "2", "--json", str(tmp_path / "p.json")]) == 0
    assert sorted(p.name for p in tmp_path.glob("out.p*.bvh")) == ["out.p1.bvh", "out.p2.bvh"]
    frames = json.loads((tmp_path / "p.json").read_text())
    assert len(frames) == 30 and [f["frame"] for f in frames] == list(range(10, 40))
    gt = session["people_gt_root_positions"][:, 10:]  # (2, F, 3) the performers' pelvis, clip world
    for k, f in enumerate(frames):
        assert sorted(p["person"] for p in f["people"]) == [1, 2]
        assert set(f["people"][0]) == {"person", "state", "root_position", "rotations", "offsets", "contacts",
                                       "positions"}
        # the calibrated world is the clip's moved and turned: the people's distance apart is the same
        a, b = (np.asarray(p["root_position"])[[0, 2]] for p in f["people"])
        assert np.linalg.norm(a - b) == pytest.approx(np.linalg.norm(gt[0, k, [0, 2]] - gt[1, k, [0, 2]]), abs=0.3)
    assert read_bvh(tmp_path / "out.p1.bvh").n_frames == 30


def test_evaluate_people_scores_each_performer(clips):
    """evaluation.people on a short crossing take with the non-learned baseline: each performer
    keeps one id, is tracked in every visible frame, and has an MJPE beside their MJPE alone."""
    from evaluation.people import evaluate_people, format_people
    from model.baseline import PointFitBaseline
    from tracker import build_tracker

    def factory(calibration, max_people):
        return build_tracker(PointFitBaseline(), body_scale=False, calibration=calibration, max_people=max_people)

    result = evaluate_people([c.slice(0, 24) for c in clips], factory, layout="behind", seed=1)
    assert result["identity_switches"] == 0 and result["false_people"] == 0
    for p in result["performers"]:
        assert p["visible_frames"] > 0 and p["tracked_pct"] == 100.0 and len(p["ids"]) == 1
        assert np.isfinite(p["mjpe_cm"]) and np.isfinite(p["mjpe_alone_cm"])
    assert "performer 2" in format_people(result)
