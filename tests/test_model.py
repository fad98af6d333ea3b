"""Shapes of every block, a tiny overfit run, checkpoint round trip, the runtime step."""

from pathlib import Path

import numpy as np
import pytest
import torch

from evaluation.dataset import frame_centroids, point_cache
from model.bvh import read_bvh
from model.config import G_DIM, LOCAL_JOINTS, X_DIM, MovinConfig
from model.cvae import MovinCVAE
from model.features import decode_pose, pose_features
from model.global_mlp import GlobalDeMLP, GlobalMLP
from model.moe_decoder import MoEDecoder
from model.point_encoder import FrameEncoder, HistoryFusion
from model.skeleton_gcn import SkeletonDeGCN, SkeletonGCN
from model.transformer_encoder import LatentEncoder

CLIP = Path(__file__).resolve().parents[1] / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"
CFG = MovinConfig()
B, J = 3, len(LOCAL_JOINTS)


def test_block_shapes():
    C, Z = CFG.channels, CFG.latent
    pts = torch.randn(B, 256, 3)
    c1, g1 = torch.randint(0, 256, (B, 64)), torch.randint(0, 256, (B, 64, 16))
    c2, g2 = torch.randint(0, 64, (B, 16)), torch.randint(0, 64, (B, 16, 8))
    assert FrameEncoder(CFG)(pts, c1, g1, c2, g2).shape == (B, CFG.point_channels)
    H = len(CFG.history)
    fused = HistoryFusion(CFG)(torch.randn(B, H, CFG.point_channels), torch.randn(B, H, 3), torch.ones(B, H))
    assert fused.shape == (B, C)
    assert SkeletonGCN(CFG)(torch.randn(B, J, X_DIM)).shape == (B, C)
    assert SkeletonDeGCN(CFG)(torch.randn(B, C)).shape == (B, J, X_DIM)
    assert GlobalMLP(CFG)(torch.randn(B, G_DIM)).shape == (B, C)
    assert GlobalDeMLP(CFG)(torch.randn(B, C)).shape == (B, G_DIM)
    mu, logvar = LatentEncoder(CFG)(*[torch.randn(B, C) for _ in range(5)])
    assert mu.shape == logvar.shape == (B, Z)
    assert MoEDecoder(CFG)(torch.randn(B, Z), torch.randn(B, 3 * C)).shape == (B, 2 * C)


def test_moe_blending_weights_equals_blending_outputs():
    from model.moe_decoder import MoELayer

    layer = MoELayer(8, 5, 4)
    for B in (2, 16):  # the live path (small batch) and the training path compute it differently
        h, alpha = torch.randn(B, 5), torch.softmax(torch.randn(B, 8), -1)
        per_expert = torch.einsum("bi,eio->beo", h, layer.w) + layer.b  # (B, E, O)
        expect = (alpha[..., None] * per_expert).sum(1).detach()
        np.testing.assert_allclose(layer(h, alpha).detach(), expect, atol=1e-5)


def test_features_round_trip_on_clip():
    m = read_bvh(CLIP, fps=20).slice(0, 30)
    sk = m.skeleton.with_offsets(m.l_translations[0])
    centroids = np.zeros((30, 3))
    centroids[:, [0, 2]] = m.l_translations[:, 1, [0, 2]] + 0.05
    g, x, g_pos = pose_features(sk, m.l_translations[:, 1], m.l_rotations, np.zeros((30, 2)), centroids)
    assert g.shape == (30, G_DIM) and x.shape == (30, J, X_DIM)
    pose = decode_pose(sk, g[10], x[10], centroids[10])
    np.testing.assert_allclose(pose["positions"][1:], g_pos[10][1:], atol=1e-4)  # joint_Root: under the pelvis
    np.testing.assert_allclose(pose["offsets"][2:], sk.offsets[2:], atol=1e-4)


def synthetic_cache(folder: Path, n_seq: int = 2, frames: int = 60) -> None:
    """Points sampled on the bones of the committed demo clip (no simulator needed)."""
    rng = np.random.default_rng(0)
    m = read_bvh(CLIP, fps=20)
    sk = m.skeleton.with_offsets(m.l_translations[0])
    (folder / "train").mkdir(parents=True)
    for s in range(n_seq):
        mm = m.slice(s * frames, (s + 1) * frames)
        g_pos = mm.global_positions()
        j = rng.integers(2, 22, (frames, 256))
        a = rng.random((frames, 256, 1))
        pts = (g_pos[np.arange(frames)[:, None], j] * a + g_pos[np.arange(frames)[:, None], sk.parents[j]] * (1 - a))
        pts = (pts + rng.normal(0, 0.02, pts.shape)).astype(np.float32)
        valid = np.ones((frames, 256), bool)
        valid[:, 200:] = False
        c = frame_centroids(pts, valid)
        seq = point_cache(pts, valid, c, CFG)
        g, x, _ = pose_features(sk, mm.l_translations[:, 1], mm.l_rotations, np.zeros((frames, 2)), c)
        seq.update(g=g, x=x, centroids=c.astype(np.float32), offsets=sk.offsets.astype(np.float32))
        np.savez(folder / "train" / f"seq{s}.npz", **seq)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from model.train import TrainConfig, train

    root = tmp_path_factory.mktemp("tiny")
    synthetic_cache(root / "cache")
    torch.manual_seed(0)
    cfg = TrainConfig(cache=str(root / "cache"), out=str(root / "run"), steps=60, batch=8, rollout=4, lr=3e-3, warmup=5,
                      log_every=10, ckpt_every=20, threads=1)
    path = train(cfg)
    return path, root


def test_tiny_overfit_lowers_the_loss(tiny_run):
    import json

    path, root = tiny_run
    log = [json.loads(line) for line in (root / "run" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < 0.8 * log[0]["loss"], log
    assert (root / "run" / "loss_curves.png").stat().st_size > 1000
    assert (root / "run" / "train_config.json").exists()


def test_checkpoint_round_trip_and_runtime(tiny_run):
    from model.runtime import PoseEstimator, load_checkpoint

    path, _ = tiny_run
    ck = load_checkpoint(path)
    model = MovinCVAE(MovinConfig.from_dict(ck["config"]))
    model.load_state_dict(ck["state_dict"])
    est = PoseEstimator.from_checkpoint(path)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(est.model.state_dict()[k], v)
    pts = np.random.default_rng(1).normal(size=(256, 3)).astype(np.float32) * 0.3 + [0, 1, 3]
    valid = np.ones(256, bool)
    a = est.step(pts, valid)
    assert a.rotations.shape == (22, 4) and a.positions.shape == (22, 3) and np.isfinite(a.positions).all()
    est.reset()
    b = est.step(pts, valid)
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-6)  # deterministic with z = mean
    empty = est.step(np.zeros((256, 3), np.float32), np.zeros(256, bool))
    assert np.isfinite(empty.positions).all()
    with pytest.raises(ValueError, match="need sampled"):
        est.step(pts[:10], valid[:10])


@pytest.mark.parametrize("backend", ["onnx", "torchscript"])
def test_compiled_live_step_matches_the_eager_model(tiny_run, backend):
    """The ONNX Runtime (default) and TorchScript live paths give the eager model's poses, history and all."""
    from model.runtime import PoseEstimator

    path, _ = tiny_run
    fast = PoseEstimator.from_checkpoint(path, backend=backend)
    eager = PoseEstimator.from_checkpoint(path, backend="eager")
    assert fast.backend == backend and eager.backend == "eager"
    rng = np.random.default_rng(3)
    for k in range(25):  # past the longest history offset (20 frames)
        pts = (rng.normal(size=(256, 3)) * 0.3 + [0.02 * k, 1, 3]).astype(np.float32)
        valid = np.arange(256) < 180 + k
        a, b = fast.step(pts, valid), eager.step(pts, valid)
        np.testing.assert_allclose(a.positions, b.positions, atol=1e-5)
        np.testing.assert_allclose(a.contacts, b.contacts, atol=1e-5)
        np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-5)


@pytest.mark.parametrize("variant", [{"autoregressive": False}, {"history": [0]}])
def test_onnx_live_step_of_the_ablations_matches_eager(variant):
    """The ablation variants export too (without autoregression the previous pose is not an input)."""
    from model.features import Normaliser
    from model.runtime import PoseEstimator

    torch.manual_seed(1)
    model = MovinCVAE(MovinConfig.from_dict(variant))
    norm = Normaliser(np.zeros(G_DIM), np.ones(G_DIM), np.zeros((len(LOCAL_JOINTS), X_DIM)),
                      np.ones((len(LOCAL_JOINTS), X_DIM)))
    fast, eager = PoseEstimator(model, norm, backend="onnx"), PoseEstimator(model, norm, backend="eager")
    rng = np.random.default_rng(4)
    for k in range(8):
        pts = (rng.normal(size=(256, 3)) * 0.3 + [0.02 * k, 1, 3]).astype(np.float32)
        valid = np.arange(256) < 200
        np.testing.assert_allclose(fast.step(pts, valid).positions, eager.step(pts, valid).positions, atol=1e-5)


def test_default_backend_is_onnx_runtime_and_unknown_ones_are_refused(tiny_run):
    from model.runtime import PoseEstimator

    path, _ = tiny_run
    assert PoseEstimator.from_checkpoint(path).backend == "onnx"
    with pytest.raises(ValueError, match="backend must be one of"):
        PoseEstimator.from_checkpoint(path, backend="tensorrt")


def test_bad_checkpoint_is_refused(tmp_path):
    from model.runtime import CheckpointError, load_checkpoint

    bad = tmp_path / "bad.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(CheckpointError, match="not a MOVIN checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_train_config_rejects_unknown_keys():
    from model.train import resolve_config

    assert resolve_config(["--steps=5", "--model.latent=16"]).steps == 5
    with pytest.raises(SystemExit, match="unknown key 'stepz'"):
        resolve_config(["--stepz=5"])
    with pytest.raises(SystemExit, match="unknown model key"):
        resolve_config(["--model.nope=1"])


def test_bf16_step_loss_is_within_tolerance_of_fp32(tiny_run):
    """The same batch, weights and random draws: the bf16-autocast rollout loss stays within 2 %
    of the fp32 one, and its gradients point the same way."""
    from model.config import MovinConfig
    from model.cvae import MovinCVAE
    from model.features import Normaliser
    from model.runtime import load_checkpoint
    from model.train import Batcher, Cache, TrainConfig, Trainer

    path, root = tiny_run
    ck = load_checkpoint(path)
    model = MovinCVAE(MovinConfig.from_dict(ck["config"]))
    model.load_state_dict(ck["state_dict"])
    norm = Normaliser.from_state(ck["normaliser"])
    model.train()
    cache = Cache(root / "cache" / "train")
    grads, losses = [], []
    for bf16 in (False, True):
        tcfg = TrainConfig(batch=8, rollout=4, bf16=bf16, cond_noise=0.5)
        batch = Batcher(cache, model.cfg, tcfg, np.random.default_rng(5)).sample()
        torch.manual_seed(0)
        loss, logs = Trainer(model, norm, tcfg).rollout_loss(batch, 0.5, np.random.default_rng(7))
        model.zero_grad()
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
        losses.append(float(loss.detach()))
        assert loss.dtype == torch.float32
        assert set(logs) == {"local", "global", "fk", "kl", "contact", "root", "fk_world"}
    assert losses[1] == pytest.approx(losses[0], rel=0.02)
    cos = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    assert cos > 0.95


def test_train_init_fine_tunes_from_exported_weights(tiny_run, tmp_path):
    """--init: a new run starts from an exported file's weights and normaliser (its first loss is
    the trained model's, far below a fresh one's), a fresh schedule from step 0; bad files and
    clashing --model overrides are refused by name."""
    import json

    from model.runtime import load_checkpoint
    from model.train import TrainConfig, export_checkpoint, train

    path, root = tiny_run
    exported = export_checkpoint(path, tmp_path / "weights.pt") and tmp_path / "weights.pt"
    common = dict(cache=str(root / "cache"), steps=10, batch=8, rollout=4, lr=1e-4, warmup=1, log_every=10,
                  ckpt_every=10, threads=1)
    torch.manual_seed(0)
    train(TrainConfig(out=str(tmp_path / "fresh"), **common))
    torch.manual_seed(0)
    out = train(TrainConfig(out=str(tmp_path / "tuned"), init=str(exported), **common))
    first = {name: json.loads((tmp_path / name / "log.jsonl").read_text().splitlines()[0])["loss"]
             for name in ("fresh", "tuned")}
    assert first["tuned"] < 0.7 * first["fresh"], first
    tuned, base = load_checkpoint(out), load_checkpoint(path)
    assert tuned["step"] == 10 and tuned["normaliser"].keys() == base["normaliser"].keys()
    for k, v in base["normaliser"].items():  # the file's normaliser, not one from this cache
        np.testing.assert_array_equal(np.asarray(tuned["normaliser"][k]), np.asarray(v))
    with pytest.raises(SystemExit, match="no such file"):
        train(TrainConfig(out=str(tmp_path / "x"), init=str(tmp_path / "missing.pt"), **common))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="junk.pt: cannot be read"):
        train(TrainConfig(out=str(tmp_path / "y"), init=str(tmp_path / "junk.pt"), **common))
    with pytest.raises(SystemExit, match="differ from the file's config"):
        train(TrainConfig(out=str(tmp_path / "z"), init=str(exported), model={"latent": 7}, **common))


def test_train_device_is_checked():
    from model.train import resolve_device

    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type in ("cpu", "cuda")
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises((SystemExit, RuntimeError), match="device"):
        resolve_device("tpu")


def _reference_decode(skeleton, g, x, centroid):
    """`decode_pose`'s steps in whole-array numpy on the core: the reference `PoseDecoder` is held to."""
    from model.features import LOCAL_INDEX, offsets_from_local
    from model.kinematics import forward_kinematics
    from model.pose import HIPS, local_translations
    from model.rotations import matrix_from_sixd, quat_from_matrix

    root_pos = g[:3] + centroid * np.array([1.0, 0.0, 1.0])
    mats = np.broadcast_to(np.eye(3), (skeleton.n_joints, 3, 3)).copy()  # (J, 3, 3) local rotations
    m = matrix_from_sixd(np.concatenate([g[None, 3:9], x[:, 3:9]]).astype(np.float64))
    mats[HIPS], mats[LOCAL_INDEX] = m[0], m[1:]
    rotations = quat_from_matrix(mats)
    offsets = offsets_from_local(skeleton, x[:, :3].astype(np.float64))
    l_trans = local_translations(root_pos, rotations, offsets, root="floor")
    positions, _ = forward_kinematics(skeleton.parents, l_trans, rotations)
    return {"root_position": root_pos, "rotations": rotations, "offsets": offsets,
            "contacts": np.clip(g[15:17], 0.0, 1.0).astype(np.float64), "positions": positions}


def test_pose_decoder_agrees_with_the_numpy_reference():
    from model.features import PoseDecoder
    from model.skeleton import bandai_skeleton

    rng = np.random.default_rng(3)
    m = read_bvh(CLIP, fps=20).slice(0, 5)
    for sk in (bandai_skeleton(), m.skeleton.with_offsets(m.l_translations[0])):
        decode = PoseDecoder(sk)
        for _ in range(20):
            g = rng.normal(size=G_DIM).astype(np.float32)
            x = rng.normal(size=(J, X_DIM)).astype(np.float32)
            centroid = np.array([rng.normal(), 0.0, rng.normal()])
            got, want = decode(g, x, centroid), _reference_decode(sk, g, x, centroid)
            assert got.keys() == want.keys()
            for k in want:
                assert got[k].shape == want[k].shape and got[k].dtype == want[k].dtype, k
                np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-9, err_msg=k)
    x[4, 3:6] = 0.0  # a zero 6D column: NaN for that joint, not an exception
    with np.errstate(invalid="ignore", divide="ignore"):
        assert np.isnan(decode(g, x, centroid)["rotations"]).any()
