"""The skinned mesh body: skinning, the rig it shares with the ground truth, the phenotype draw,
the sensors casting it, and that nothing downloads."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formats.session_file import SessionFile
from model.skeleton import BANDAI_JOINTS
from sim.assets import demo_clip_path
from sim.mesh_body import (
    STATURE_RANGE,
    Phenotype,
    age_param,
    age_years,
    build_mesh_body,
    draw_phenotype,
    in_test_region,
    stature,
    with_stature,
)
from sim.session import Rig, simulate_session

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rig():
    return Rig(demo_clip_path("wave"), seed=3, body="mesh:stature=1.7,weight=0.6,clothing=coat+trousers,hair=0.03",
               room="floor")


def test_skinning_the_rest_pose_gives_the_rest_mesh():
    body = build_mesh_body(Phenotype(clothing="skirt", hair=0.04))
    g, R = body.rest_pose()
    np.testing.assert_allclose(body.pose(g, R), body.rest_vertices, atol=1e-9)


def test_fast_skinning_matches_the_naive_one(rig):
    g, R = rig.pose(40)
    fast = rig.body.pose(g, R)
    sub = Phenotype(clothing="skirt")
    body = build_mesh_body(sub)
    naive = body.pose_naive(g, R)
    np.testing.assert_allclose(body.pose(g, R), naive, atol=1e-9)
    assert fast.shape == (rig.body.n_vertices, 3) and np.all(np.isfinite(fast))


def test_ground_truth_is_the_posed_rig_mapped_to_bandai(rig):
    """Each Bandai joint is the head of its Anny bone; the rig that skins the mesh carries it to
    the session's ground-truth joint (within 1 mm), and the joints sit inside the body."""
    session = SessionFile(simulate_session(demo_clip_path("wave"), seed=3, room="floor",
                                           body=rig.shape))
    assert tuple(session["joint_names"]) == BANDAI_JOINTS
    body = rig.body
    for k in (0, 20, 40, 80):
        g, R = rig.pose(k)
        M = body.skin_matrices(g, R)  # (J, 3, 4) rest -> posed of every joint's bone
        carried = np.einsum("jab,jb->ja", M[:, :, :3], body.rest_joints) + M[:, :, 3]
        assert np.abs(carried - session["gt_joint_positions"][k]).max() < 1e-3
        # the mesh around each trunk and limb joint: vertices on every side of it
        V = body.pose(g, R)
        for j in ("Hips", "Spine", "Chest", "Neck", "Head", "UpperArm_L", "LowerArm_R", "LowerLeg_L", "Foot_R"):
            p = carried[BANDAI_JOINTS.index(j)]
            near = V[np.linalg.norm(V - p, axis=1) < 0.2] - p
            assert len(near) > 10
            assert np.all(near.max(axis=0) > 0) and np.all(near.min(axis=0) < 0), j


def test_ground_truth_bones_point_where_the_clips_bones_point(rig):
    """Retargeting: the body's offsets follow the clip's bone directions with the body's lengths."""
    from model.skeleton import bandai_skeleton

    clip = bandai_skeleton().offsets
    mine = rig.body.skeleton.offsets
    for name in ("Spine", "Neck", "LowerArm_L", "Hand_L", "LowerLeg_L", "Foot_R"):
        j = BANDAI_JOINTS.index(name)
        cos = clip[j] @ mine[j] / np.linalg.norm(clip[j]) / np.linalg.norm(mine[j])
        assert cos > 0.999, name


def test_bone_lengths_follow_stature():
    lengths, statures = [], []
    for s in (1.5, 1.75, 2.0):
        p = with_stature(Phenotype(gender=0.0, age=age_param(30)), s)
        assert stature(p) == pytest.approx(s, abs=2e-3)
        body = build_mesh_body(p)
        lengths.append(body.bone_lengths())
        statures.append(s)
    lengths = np.array(lengths)
    legs = lengths[:, [BANDAI_JOINTS.index(n) for n in ("LowerLeg_L", "Foot_L")]].sum(axis=1)
    arms = lengths[:, [BANDAI_JOINTS.index(n) for n in ("LowerArm_L", "Hand_L")]].sum(axis=1)
    assert np.all(np.diff(legs) > 0) and np.all(np.diff(arms) > 0)
    # in proportion to stature within 8 %
    for limb in (legs, arms):
        ratio = limb / np.array(statures)
        assert ratio.max() / ratio.min() < 1.08
    # the body's standing pelvis height, what the root path is scaled by, grows too
    hips = [build_mesh_body(with_stature(Phenotype(gender=0.0, age=age_param(30)), s)).hips_height for s in statures]
    assert np.all(np.diff(hips) > 0)


def test_the_test_region_is_never_drawn_for_training():
    rng = np.random.default_rng(11)
    train = [draw_phenotype(rng, "train") for _ in range(150)]
    assert not any(in_test_region(p) for p in train)
    test = [draw_phenotype(rng, "test") for _ in range(30)]
    assert all(in_test_region(p) for p in test)
    for p in train + test:
        assert STATURE_RANGE[0] - 2e-3 <= stature(p) <= STATURE_RANGE[1] + 2e-3
        assert 13 - 1e-6 <= age_years(p.age) <= 70 + 1e-6
    clothing = {p.clothing for p in train}
    assert {"none", "trousers", "skirt", "coat"} <= clothing
    # the dataset builder's bodies are the training draw
    from evaluation.dataset import Variation

    assert {Variation.draw(Path(f"c{i}.bvh"), v, rng).body for i in range(3) for v in range(3)} == {"mesh"}


def test_phenotype_parse_and_errors():
    p = Phenotype.parse("height=0.4,weight=0.7,clothing=skirt,age_years=30")
    assert p.weight == 0.7 and p.clothing == "skirt" and age_years(p.age) == pytest.approx(30)
    assert Phenotype.from_dict(json.loads(p.to_json())) == p
    for text, msg in (("weight=2", "weight must be a number in [0, 1]"), ("bogus=1", "unknown keys"),
                      ("weight", "expected name=value"), ("clothing=cape", "clothing must be one of"),
                      ("weight=nan", "weight must be"), ("stature=2.9", "stature must be in")):
        with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            Phenotype.parse(text)


def test_clothes_change_the_legs_silhouette():
    bare = build_mesh_body(Phenotype(weight=0.4))
    skirt = build_mesh_body(Phenotype(weight=0.4, clothing="skirt", cloth_flare=0.1))
    trousers = build_mesh_body(Phenotype(weight=0.4, clothing="trousers", cloth_flare=0.08))

    def width_at(body, y):
        v = body.rest_vertices
        band = v[np.abs(v[:, 1] - y) < 0.05]
        return np.ptp(band[:, 0])

    knee = bare.rest_joints[BANDAI_JOINTS.index("LowerLeg_L"), 1]
    shin = 0.5 * (knee + bare.rest_joints[BANDAI_JOINTS.index("Foot_L"), 1])
    assert width_at(skirt, knee + 0.1) > width_at(bare, knee + 0.1) + 0.1
    assert width_at(trousers, shin) > width_at(bare, shin) + 0.05
    assert len(skirt.triangles) > len(bare.triangles) and skirt.two_sided.sum() > 0


@pytest.mark.parametrize("profile", ["mlx", "os1-64", "mid360", "d455"])
def test_every_profile_sees_the_mesh_body(profile):
    from formats.profiles import PROFILES

    if profile not in PROFILES:
        pytest.skip(f"no profile {profile}")
    rig = Rig(demo_clip_path("wave"), seed=5, body="mesh", profile=profile, room="floor")
    scan = rig.scan(30)
    assert scan.foreground.sum() > 20
    # the returns on the performer lie on its posed surface
    T = rig.placement.mount.T_world_sensor()
    g = scan.points[scan.foreground].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    V = rig.body_vertices(30)
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(rig.body.triangles.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(g.astype(np.float32))).numpy()
    r = np.median(np.linalg.norm(scan.points[scan.foreground], axis=1))
    std = rig.noise.range_std + rig.noise.range_std_quadratic * r**2
    assert np.median(d) < 2 * std + 0.01


def test_culling_back_faces_keeps_every_first_hit():
    """The sensor casts a skinned body against the triangles facing it only: the same hits."""
    from sim.lidar import _scene, _t_hit

    rig = Rig(demo_clip_path("wave"), seed=2, body="mesh:clothing=skirt", room="none", noise_std=0.0, dropout=0.0)
    s = rig.sensor
    V = rig.body_vertices(25)
    beams = s.body_beams(V)
    full = _t_hit(_scene(V, rig.body.triangles, 1), s._rays[beams], 1)
    _, culled = s._body_rebuild(V)
    hit = np.isfinite(full)
    assert hit.sum() > 100
    np.testing.assert_allclose(culled[hit], full[hit], atol=1e-4)
    assert np.all(~np.isfinite(culled[~hit]))


def test_mesh_session_records_the_body(tmp_path):
    from sim.cli import cmd_simulate

    out, gt = tmp_path / "s.npz", tmp_path / "gt.bvh"
    assert cmd_simulate([str(demo_clip_path("wave")), "-o", str(out), "--gt-bvh", str(gt), "--seed", "7",
                         "--body", "mesh-test", "--room", "floor"]) == 0
    sf = SessionFile.load(out)
    body = json.loads(str(sf["body"]))
    assert body["kind"] == "mesh" and in_test_region(Phenotype.from_dict(body))
    from model.bvh import read_bvh

    m = read_bvh(gt)
    np.testing.assert_allclose(m.skeleton.offsets[2:], sf["gt_offsets"][2:], atol=1e-5)
    np.testing.assert_allclose(m.global_positions(), sf["gt_joint_positions"], atol=1e-4)


def test_bad_body_arguments(capsys):
    from sim.cli import cmd_simulate

    for bad in ("mesh:weight=3", "meshy", "mesh:clothing=cape"):
        with pytest.raises(SystemExit):
            cmd_simulate([str(demo_clip_path("wave")), "--preview", "x.png", "--body", bad])
        assert "--body" in capsys.readouterr().err


def test_nothing_downloads(tmp_path):
    """A mesh session with every socket refused: the body comes from the committed asset; neither
    anny nor torch is imported."""
    code = """
import socket, sys
def refuse(*a, **k):
    raise OSError("network is off in this test")
socket.socket.connect = refuse
socket.create_connection = refuse
from sim.session import simulate_session
from sim.assets import demo_clip_path
s = simulate_session(demo_clip_path("wave").as_posix(), body="mesh", seed=1, room="floor")
assert s["foreground"].sum() > 100
assert "anny" not in sys.modules and "torch" not in sys.modules and "requests" not in sys.modules, \\
    sorted(m for m in ("anny", "torch", "requests") if m in sys.modules)
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("ok")
    assert socket.socket.connect is not None


def test_apose_fit_recovers_bone_lengths_of_a_bare_held_out_body():
    from sim.performer_fit import bone_length_error_pct, fit_apose, simulate_apose, stature_skeleton

    p = with_stature(Phenotype(gender=0.9, age=age_param(40), weight=0.85, muscle=0.2, proportions=0.3), 1.66)
    assert in_test_region(p)
    body = build_mesh_body(p)
    pts, sensor = simulate_apose(body, np.random.default_rng(0))
    fit = fit_apose(pts, sensor)
    err = bone_length_error_pct(fit.skeleton, body.skeleton)
    assert err < 5.0, err  # 4.04 % measured
    assert abs(stature(fit.phenotype) - 1.66) < 0.05
    # better than the average build at a stature 5 cm off
    assert err < bone_length_error_pct(stature_skeleton(1.71), body.skeleton)


def test_body_scale_streams_the_calibrated_lengths():
    from model.bodyscale import BodyScale
    from model.pose import PoseFrame
    from model.skeleton import bandai_skeleton, standing_rotations

    sk = bandai_skeleton()
    rot = standing_rotations()
    from model.kinematics import forward_kinematics
    from model.pose import local_translations

    root = np.array([0.3, 0.94, -1.0])
    pos, _ = forward_kinematics(sk.parents, local_translations(root, rot, sk.offsets, root="origin"), rot)
    pose = PoseFrame(root, rot, sk.offsets.copy(), np.zeros(2), pos)
    lengths = np.linalg.norm(sk.offsets, axis=1) * 1.1
    bs = BodyScale(sk)
    bs.calibrate(lengths)
    out = bs.apply(pose, np.zeros((10, 3)), np.zeros(10, dtype=bool))
    np.testing.assert_allclose(np.linalg.norm(out.offsets[2:], axis=1), lengths[2:], rtol=1e-9)
    assert out.root_position[1] == pytest.approx(0.94 * 1.1)
    bs.reset()  # losing the person keeps the calibration
    assert bs.lengths is not None
    bs.calibrate(None)
    assert bs.apply(pose, np.zeros((10, 3)), np.zeros(10, dtype=bool)) is pose
    with pytest.raises(ValueError, match="bone lengths"):
        bs.calibrate(np.full(3, 0.1))
