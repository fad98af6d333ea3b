"""The lent-GPU path on the CPU with tiny settings: pack the cache, unpack it, train, export."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from test_model import synthetic_cache

from model.cachepack import pack, unpack
from model.config import MovinConfig
from model.pointops import precompute_groups

ROOT = Path(__file__).resolve().parents[1]
CFG = MovinConfig()


def test_pack_round_trip_keeps_features_and_groupings(tmp_path):
    synthetic_cache(tmp_path / "cache", n_seq=2, frames=40)
    (tmp_path / "cache" / "val").mkdir()
    src = sorted((tmp_path / "cache" / "train").glob("*.npz"))
    (tmp_path / "cache" / "val" / "v.npz").write_bytes(src[0].read_bytes())
    summary = pack(tmp_path / "cache", tmp_path / "pack.npz", max_mb=50)
    assert summary == {"val": (1, 40), "train": (2, 80)}
    assert unpack(tmp_path / "pack.npz", tmp_path / "out", workers=2) == {"train": (2, 80), "val": (1, 40)}
    for f in src:
        a, b = np.load(f), np.load(tmp_path / "out" / "train" / f.name)
        np.testing.assert_array_equal(a["points"], b["points"])
        np.testing.assert_allclose(b["x"], a["x"], rtol=2e-3, atol=2e-3)
        np.testing.assert_allclose(b["g"], a["g"], rtol=2e-3, atol=2e-3)
        # groupings: the builder's op, rerun on the stored (float16) points
        pts = a["points"].astype(np.float32)
        for i in (0, 17, 39):
            want = precompute_groups(pts[i], np.any(pts[i] != 0, axis=-1), sa1=CFG.sa1, sa2=CFG.sa2)
            for k, v in want.items():
                np.testing.assert_array_equal(b[k][i], v.astype(np.uint8), err_msg=k)
                assert b[k].dtype == a[k].dtype
        np.testing.assert_array_equal(a["present"], b["present"])
    # a budget smaller than one sequence packs no training sequence and says so
    assert pack(tmp_path / "cache", tmp_path / "small.npz", max_mb=0.01).get("train") is None


def test_gpu_script_trains_from_a_pack_on_the_cpu(tmp_path):
    synthetic_cache(tmp_path / "cache", n_seq=2, frames=40)
    pack(tmp_path / "cache", tmp_path / "pack.npz")
    # the interpreter running the tests first on PATH: the script calls `python`, as on the GPU machine
    path = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")])
    env = {**os.environ, "PATH": path, "PACK": str(tmp_path / "pack.npz"), "OUT": str(tmp_path / "out"),
           "WORK": str(tmp_path / "w"),
           "DEVICE": "cpu", "BF16": "false", "STEPS": "4", "BATCH": "4", "MINUTES": "2",
           "EXTRA": "--rollout=4 --warmup=1 --log_every=2 --ckpt_every=2 --threads=1", "OMP_NUM_THREADS": "1"}
    run = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_train.sh")], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "step 4/4" in run.stdout
    ck = torch.load(tmp_path / "out" / "movin.pt", weights_only=False)
    assert ck["training"]["step"] == 4 and "optimizer" not in ck
    assert (tmp_path / "out" / "log.jsonl").exists() and (tmp_path / "out" / "train.log").exists()
