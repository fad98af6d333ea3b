"""Bone lengths of held-out mesh bodies from the cloud: an A-pose fit, and the first second's stature.

`python scripts/measure_calibration.py [-n 12] [--seed 0]`: draws held-out phenotypes
(`sim.mesh_body.draw_phenotype(rng, "test")`), and for each
- simulates one ML-X frame of the body holding the A-pose (its rest pose) 3 m from the sensor,
  facing it, and fits the body model to the returns (`sim.performer_fit.fit_apose`);
- simulates the first second (20 frames) of the bundled walk on it and reads its stature from
  the cloud's top (the median over frames of the highest return, plus the bias measured on
  training-draw bodies), then takes the skeleton of the average build at that stature;
and prints the mean bone-length error (mean over bones of |error| / length) of each.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from sim.assets import demo_clip_path
from sim.mesh_body import build_mesh_body, draw_phenotype, stature
from sim.performer_fit import bone_length_error_pct, fit_apose, simulate_apose, stature_skeleton
from sim.session import Rig


def first_second_top(phen, seed):
    rig = Rig(demo_clip_path("walk"), seed=seed, body=phen, room="floor")
    tops = []
    for k in range(20):
        s = rig.scan_clip_frame(k, rig.rng, k)
        T = rig.placement.mount.T_world_sensor()
        g = s.points[s.foreground].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        if len(g) > 30:
            tops.append(g[:, 1].max() - rig.floor_y)
    return float(np.median(tops))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    # the stature reader's bias, from training-draw bodies (never the held-out ones)
    bias = [stature(p) - first_second_top(p, 100 + i) for i, p in enumerate(draw_phenotype(rng, "train")
                                                                              for _ in range(6))]
    bias = float(np.median(bias))
    rows = []
    for i in range(args.n):
        p = draw_phenotype(rng, "test")
        body = build_mesh_body(p)
        pts, sensor = simulate_apose(body, rng)
        fit = fit_apose(pts, sensor, seed=i)
        top = first_second_top(p, 200 + i)
        rows.append({
            "stature": round(stature(p), 3), "clothing": p.clothing, "points": len(pts),
            "apose_fit_pct": round(bone_length_error_pct(fit.skeleton, body.skeleton), 2),
            "first_second_pct": round(bone_length_error_pct(stature_skeleton(top + bias), body.skeleton), 2),
            "fit_rms_mm": round(fit.rms_m * 1000, 1), "evaluations": fit.evaluations,
        })
        print(json.dumps(rows[-1]), flush=True)
    for key in ("apose_fit_pct", "first_second_pct"):
        v = np.array([r[key] for r in rows])
        bare = np.array([r[key] for r in rows if r["clothing"] == "none"])
        print(f"{key}: mean {v.mean():.2f} %, median {np.median(v):.2f} %, max {v.max():.2f} % over {len(v)} "
              f"held-out bodies; bare ones {bare.mean() if len(bare) else float('nan'):.2f} % ({len(bare)})")
    print(f"stature bias (training draw): {bias * 100:.1f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
