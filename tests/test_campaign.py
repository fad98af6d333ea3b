"""The training campaign's guarantees: exact resume from the state file, the view frame, the live
validation (deterministic, and the same numbers as `movin evaluate`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.bvh import read_bvh
from model.config import MovinConfig
from model.cvae import MovinCVAE
from model.features import Normaliser, pose_features
from model.rotations import quat_from_axis_angle, quat_mul
from model.skeleton import bandai_skeleton
from model.viewframe import turn, turn_g, view_yaw
from tests.test_model import synthetic_cache

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"
RECIPE = dict(batch=8, rollout=4, lr=3e-3, warmup=2, log_every=1, ckpt_every=3, threads=1, ema=0.9,
              hist_grad=False, prev_dropout=0.2, cold_start=0.3, w_root=5.0, end_weight=2.0, std_floor=0.01,
              cond_noise=0.5, sampling_max=1.0, model={"view_frame": True, "contact_logits": True})


def _losses(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    """Stopped at step 3 and resumed from the one state file (weights, EMA, bf16 moments, step,
    RNG), a run gives the losses of one that never stopped, step for step."""
    from model.train import TrainConfig, train

    synthetic_cache(tmp_path / "cache")
    common = dict(cache=str(tmp_path / "cache"), steps=6, **RECIPE)
    train(TrainConfig(out=str(tmp_path / "a"), state=str(tmp_path / "a.pt"), **common))
    train(TrainConfig(out=str(tmp_path / "b"), state=str(tmp_path / "b.pt"), stop_at=3, **common))
    assert [e["step"] for e in _losses(tmp_path / "b")] == [1, 2, 3]
    train(TrainConfig(out=str(tmp_path / "b"), state=str(tmp_path / "b.pt"), **common))
    a, b = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert [e["step"] for e in b] == [1, 2, 3, 4, 5, 6]
    for ea, eb in zip(a, b, strict=True):
        for key in ("loss", "local", "global", "fk", "contact", "root", "kl"):
            assert ea[key] == eb[key], (ea["step"], key)
    sa, sb = (torch.load(tmp_path / n, weights_only=False) for n in ("a.pt", "b.pt"))
    assert sa["step"] == sb["step"] == 6
    for k, v in sa["ema"].items():
        torch.testing.assert_close(sb["ema"][k], v, rtol=0, atol=0)
    moments = [v for st in sa["optimizer"]["state"].values() for k, v in st.items() if k.startswith("exp_avg")]
    assert moments and all(v.dtype == torch.bfloat16 for v in moments)


def test_view_frame_round_trips_clouds_and_features():
    """Turning by -yaw and back is the identity; the features of a motion turned about the
    sensor's vertical are the turned features of the motion (x unchanged), and the view frame
    makes them equal whatever the turn."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(256, 3)) + [1.0, 1.0, 3.0]
    yaw = view_yaw(pts.mean(0))
    np.testing.assert_allclose(turn(turn(pts, -yaw), yaw), pts, atol=1e-12)
    ahead = turn(pts.mean(0), -yaw)
    assert abs(ahead[0]) < 1e-12 and ahead[2] > 0  # the sensor's ray to the person is +z

    m = read_bvh(CLIP, fps=20).slice(0, 40)
    sk = bandai_skeleton().with_offsets(m.l_translations[0])
    root, rot = m.l_translations[:, 1] + [0.5, 0.0, 3.0], m.l_rotations
    centroids = root * [1.0, 0.0, 1.0] + [0.02, 0.0, -0.05]
    g, x, _ = pose_features(sk, root, rot, np.zeros((40, 2)), centroids)
    a = 0.7
    q = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]) * a)
    rot_t = rot.copy()
    rot_t[:, 1] = quat_mul(q[None], rot[:, 1])
    g_t, x_t, _ = pose_features(sk, turn(root, a), rot_t, np.zeros((40, 2)), turn(centroids, a))
    np.testing.assert_allclose(g_t, turn_g(g, a), atol=2e-5)
    np.testing.assert_allclose(x_t, x, atol=2e-5)
    v, v_t = turn_g(g, -view_yaw(centroids)), turn_g(g_t, -view_yaw(turn(centroids, a)))
    np.testing.assert_allclose(v_t, v, atol=2e-5)
    np.testing.assert_allclose(turn_g(v, view_yaw(centroids)), g, atol=2e-5)


def _view_model() -> tuple[MovinCVAE, Normaliser]:
    from model.config import G_DIM, LOCAL_JOINTS, X_DIM

    torch.manual_seed(0)
    model = MovinCVAE(MovinConfig(view_frame=True, contact_logits=True))
    J = len(LOCAL_JOINTS)
    rng = np.random.default_rng(0)
    norm = Normaliser(rng.normal(0, 0.1, G_DIM), np.full(G_DIM, 0.3), rng.normal(0, 0.1, (J, X_DIM)),
                      np.full((J, X_DIM), 0.2))
    return model, norm


def test_view_frame_estimator_turns_with_the_scene():
    """A scene turned about the sensor's vertical gives the same poses, turned: the estimator sees
    each frame from its view, so where the person stands in the field of view does not matter."""
    from model.runtime import PoseEstimator

    model, norm = _view_model()
    est = PoseEstimator(model, norm, backend="eager", threads=None)
    rng = np.random.default_rng(1)
    frames = [rng.normal(size=(256, 3)).astype(np.float32) * 0.25 + [0.3 + 0.05 * k, 1.0, 3.0] for k in range(8)]
    valid = np.ones(256, bool)
    a = 0.9
    q = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]) * a)
    est.reset()
    plain = [est.step(f, valid) for f in frames]
    est.reset()
    turned = [est.step(turn(f, a).astype(np.float32), valid) for f in frames]
    for p, t in zip(plain, turned, strict=True):
        np.testing.assert_allclose(t.root_position, turn(p.root_position, a), atol=2e-4)
        np.testing.assert_allclose(t.positions, turn(p.positions, a), atol=2e-4)
        np.testing.assert_allclose(np.abs(np.sum(t.rotations[1] * quat_mul(q, p.rotations[1]))), 1.0, atol=1e-4)
        np.testing.assert_allclose(t.rotations[2:], p.rotations[2:], atol=1e-4)
        assert ((t.contacts >= 0) & (t.contacts <= 1)).all()


def test_live_validation_is_deterministic_and_matches_evaluate(tmp_path):
    """The live validation scores the same clip twice alike, from a fresh prepare or from its
    cache, and gives the numbers `movin evaluate`'s own path gives on that clip."""
    from evaluation.evaluate import evaluate_clip
    from evaluation.live_val import prepare_side, score_side
    from model.metrics import MetricAccumulator
    from model.runtime import PoseEstimator

    est = PoseEstimator.from_checkpoint(None, backend="eager", threads=None)
    prepared = prepare_side([CLIP], seed=11, frames=60, body="random", cache_dir=tmp_path)
    again = prepare_side([CLIP], seed=11, frames=60, body="random", cache_dir=tmp_path)  # from the cache
    a, b = score_side(est, prepared), score_side(est, again)
    assert a["n_frames"] > 40 and np.isfinite(a["joint_pos_cm"])
    for k in ("joint_pos_cm", "pelvis_pos_cm", "pelvis_rot_deg", "contact_acc_pct"):
        assert a[k] == b[k], k
    res = evaluate_clip(CLIP, {"row": (est, False, None)}, seed=11, max_frames=60, body="random")
    acc = MetricAccumulator(fps=20.0)
    pred = res["pred"]["row"]
    acc.add(pred, {**res["gt"], "valid": np.isfinite(pred["root"]).all(axis=1)})
    ref = acc.result()
    for k in ("joint_pos_cm", "pelvis_pos_cm", "contact_acc_pct"):
        assert a[k] == pytest.approx(ref[k], abs=1e-9), k


def test_frozen_encoder_cache_gives_the_encoders_features(tmp_path):
    """The features computed once for a frozen encoder are the encoder's on those frames (in the
    view frame), and a rollout on them has the loss of one that runs the encoder."""
    from model.train import Batcher, Cache, TrainConfig, Trainer, encoder_features, normaliser_from

    synthetic_cache(tmp_path / "cache")
    cache = Cache(tmp_path / "cache" / "train")
    cfg = MovinConfig(view_frame=True, contact_logits=True)
    torch.manual_seed(0)
    model = MovinCVAE(cfg).eval()
    feats = encoder_features(model.frame_encoder, cache, cfg, chunk=17)
    assert feats.shape == (cache.n_frames, cfg.point_channels) and feats.dtype == np.float32
    d = cache.data
    pick = np.array([0, 5, 59, 60, 119])
    pts = turn(d["points"][pick].astype(np.float32), -view_yaw(d["centroids"][pick])[:, None])
    with torch.no_grad():
        ref = model.frame_encoder(torch.as_tensor(pts), *(torch.as_tensor(d[k][pick], dtype=torch.long)
                                                           for k in ("c1", "g1", "c2", "g2"))).numpy()
    np.testing.assert_allclose(feats[pick], ref, rtol=1e-5, atol=1e-6)
    tcfg = TrainConfig(batch=4, rollout=3, **{k: v for k, v in RECIPE.items() if k not in ("batch", "rollout")})
    norm = normaliser_from(cache, tcfg, cfg)
    losses = []
    for frozen in (False, True):
        b = Batcher(cache, cfg, tcfg, np.random.default_rng(3))
        if frozen:
            b.feats = feats
        torch.manual_seed(1)
        with torch.no_grad():
            loss, _ = Trainer(model, norm, tcfg).rollout_loss(b.sample(), 0.5, np.random.default_rng(4))
        losses.append(float(loss))
    assert losses[1] == pytest.approx(losses[0], rel=1e-5)


def test_takes_join_clips_in_place_and_measure_error_over_time():
    """A take is its clips back to back, each re-centred on the first one's mean place; a perfect
    prediction has no error in any window, and an error that grows with time shows in the last 20 s."""
    from evaluation.take import concat_take, error_over_time

    clips = [CLIP, REPO / "sim" / "assets" / "dataset-1_byebye_normal_001.bvh"]
    parts = [read_bvh(c, fps=20) for c in clips]
    take = concat_take(clips)
    assert take.n_frames == sum(p.n_frames for p in parts)
    a = parts[0].n_frames
    np.testing.assert_allclose(take.l_translations[a:, 1, [0, 2]].mean(0), take.l_translations[:a, 1, [0, 2]].mean(0),
                               atol=1e-9)
    np.testing.assert_array_equal(take.l_rotations[a:], parts[1].l_rotations)

    F = 900  # 45 s at 20 Hz
    sk = bandai_skeleton()
    m = read_bvh(CLIP, fps=20)
    idx = np.arange(F) % m.n_frames
    gt = {"positions": m.global_positions()[idx], "rotations": m.l_rotations[idx], "root": m.l_translations[idx, 1],
          "contacts": np.zeros((F, 2)), "offsets": sk.offsets}
    pred = {"positions": gt["positions"].copy(), "rotations": gt["rotations"].copy(), "root": gt["root"].copy(),
            "contacts": np.zeros((F, 2)), "offsets": np.repeat(sk.offsets[None], F, axis=0)}
    r = error_over_time(pred, gt)
    assert len(r["mjpe_cm"]) == 9 and max(r["mjpe_cm"]) < 1e-6 and r["seconds"] == 45.0
    drift = np.linspace(0.0, 0.2, F)[:, None]  # the pelvis frame's positions drift away with time
    pred["positions"] = gt["positions"] + np.concatenate([np.zeros((F, 1)), drift, np.zeros((F, 1))], 1)[:, None]
    pred["positions"][:, :2] = gt["positions"][:, :2]  # joint_Root and the pelvis stay true
    r = error_over_time(pred, gt)
    assert r["last_cm"] > 2 * r["first_cm"] > 0 and np.all(np.diff(r["mjpe_cm"]) > 0)


def test_one_yaws_fast_turns_equal_the_broadcast_ones():
    """The live step's case (one yaw, a Python float: a 2 x 2 product, Python floats for g) turns
    as the broadcast arrays do."""
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(256, 3)).astype(np.float32)
    np.testing.assert_allclose(turn(pts, 0.8), turn(pts, np.full(256, 0.8)), atol=1e-6)
    g = rng.normal(size=17)
    np.testing.assert_allclose(turn_g(g, -1.3), turn_g(g[None], np.array([-1.3]))[0], atol=1e-12)


def test_world_fk_term_sees_a_wrong_facing_the_character_frame_does_not():
    """The facing term (w_fk_world) is zero for the true pose and grows with a body turned the wrong
    way, which the character-frame FK term cannot see (it is the same pose)."""
    from model.train import TrainConfig, Trainer
    from model.viewframe import turn_torch

    cfg = MovinConfig(view_frame=True, contact_logits=True)
    model = MovinCVAE(cfg)
    norm = Normaliser(np.zeros(17), np.ones(17), np.zeros((20, 15)), np.ones((20, 15)))
    tr = Trainer(model, norm, TrainConfig(end_weight=2.0, threads=1))
    g = torch.tensor(np.random.default_rng(0).normal(size=(3, 20, 3)) * 0.3, dtype=torch.float32)
    sixd = torch.tensor([[1.0, 0, 0, 0, 1, 0]] * 3)  # identity: columns (1, 0, 0) and (0, 1, 0)
    assert float(tr.fk_world_error(g, sixd, g, sixd)) == 0.0
    errs = []
    for deg in (10.0, 90.0, 180.0):
        yaw = torch.full((3, 1), np.radians(deg), dtype=torch.float32)
        turned = turn_torch(sixd.reshape(3, 2, 3), yaw).reshape(3, 6)
        errs.append(float(tr.fk_world_error(g, turned, g, sixd)))
    assert 0.0 < errs[0] < errs[1] < errs[2]


def test_a_cache_of_several_folders_trains_on_all_of_them(tmp_path):
    """`cache` may join folders (capsule and mesh bodies): the training side is every folder's
    sequences, and no rollout window crosses from one sequence into another."""
    from model.train import Cache, cache_folders

    synthetic_cache(tmp_path / "a")
    synthetic_cache(tmp_path / "b")
    one = Cache(tmp_path / "a" / "train")
    both = Cache([f / "train" for f in cache_folders(f"{tmp_path / 'a'}, {tmp_path / 'b'}")])
    assert both.n_sequences == 2 * one.n_sequences and both.n_frames == 2 * one.n_frames
    starts = both.window_starts(4)
    assert np.all(both.seq_start[starts] == both.seq_start[starts + 3])
    assert np.all(starts - 1 >= both.seq_start[starts])
    with pytest.raises(SystemExit, match="names no folder"):
        cache_folders(" , ")


def test_a_run_validates_its_last_weights_before_it_stops(tmp_path):
    """A run stopped between validations validates its last weights first, so every run's end is
    on the curve; resumed at that step, it stops at once without validating again."""
    from model.train import TrainConfig, train

    calls = []

    def validator(model, norm):
        calls.append(1)
        return {"score": 1.5}

    synthetic_cache(tmp_path / "cache")
    common = dict(cache=str(tmp_path / "cache"), steps=6, out=str(tmp_path / "a"), state=str(tmp_path / "a.pt"),
                  val_every=100, stop_at=2, **RECIPE)
    train(TrainConfig(**common), validator=validator)
    live = [e for e in _losses(tmp_path / "a") if "live_score" in e]
    assert [(e["step"], e["live_score"], e["frames_seen"]) for e in live] == [(2, 1.5, 2 * 8 * 4)]
    train(TrainConfig(**common), validator=validator)
    assert len(calls) == 1 and torch.load(tmp_path / "a.pt", weights_only=False)["step"] == 2
