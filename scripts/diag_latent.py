"""Does z carry the target, and how much does the model lean on its previous pose?

    python scripts/diag_latent.py model/weights/campaign-state.pt

Teacher-forced one-step FK error (cm) on validation batches of the cache: with the posterior's z,
with z = 0 (the live path's), and with z = 0 and the previous pose zeroed (the points alone); the
KL in nats a frame. A state file is scored on its EMA weights.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from model.config import MovinConfig
from model.cvae import MovinCVAE
from model.features import Normaliser
from model.train import Batcher, Cache, Trainer, resolve_config


def main(path: str, batches: int = 6) -> dict:
    torch.set_num_threads(1)
    ck = torch.load(path, weights_only=False, map_location="cpu")
    tc = resolve_config(["--config", "model/weights/campaign.json"])
    cfg = MovinConfig.from_dict(ck.get("config") or tc.model)
    model = MovinCVAE(cfg)
    weights = ck["state_dict"]
    if ck.get("ema"):
        weights = {**weights, **{k: v.float() for k, v in ck["ema"].items()}}
    model.load_state_dict(weights)
    model.eval()
    tr = Trainer(model, Normaliser.from_state(ck["normaliser"]), tc)
    batcher = Batcher(Cache(Path(tc.cache.split(",")[0]) / "val"), cfg, tc, np.random.default_rng(7))
    out: dict[str, list[float]] = {"posterior": [], "z0": [], "z0_no_previous": [], "kl_nats": []}
    with torch.no_grad():
        for _ in range(batches):
            b = batcher.sample()
            feats = tr.encode(b)
            g_n, x_n = (b["g"] - tr.gm) / tr.gs, (b["x"] - tr.xm) / tr.xs
            g_prev, x_prev = (b["g_prev"] - tr.gm) / tr.gs, (b["x_prev"] - tr.xm) / tr.xs
            idx = b["inverse"][:, 0]
            f_p = model.embed_points(feats[idx], b["offsets_c"][:, 0], b["present"][idx])

            def fk_cm(x_hat, b=b):
                pos = tr.fk_positions(x_hat * tr.xs + tr.xm, b["bone"])
                return float((pos - b["x"][:, 0, :, :3]).norm(dim=-1).mean()) * 100

            f_x, f_g = model.embed_condition(x_prev, g_prev)
            mu, logvar = model.latent_encoder(f_p, f_x, f_g, model.gcn(x_n[:, 0]), model.mlp(g_n[:, 0]))
            z0 = torch.zeros_like(mu)
            f_x0, f_g0 = model.embed_condition(torch.zeros_like(x_prev), torch.zeros_like(g_prev))
            out["posterior"].append(fk_cm(model.generate(mu, f_p, f_x, f_g)[0]))
            out["z0"].append(fk_cm(model.generate(z0, f_p, f_x, f_g)[0]))
            out["z0_no_previous"].append(fk_cm(model.generate(z0, f_p, f_x0, f_g0)[0]))
            out["kl_nats"].append(float((-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()))
    return {k: round(float(np.mean(v)), 3) for k, v in out.items()}


if __name__ == "__main__":
    print(main(sys.argv[1]))
