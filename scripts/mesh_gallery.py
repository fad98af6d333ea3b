"""Draw the docs' gallery of simulated mesh bodies (docs/mesh_bodies.png).

Six performers of different statures, builds and clothes, each walking past an ML-X 3 m away,
with the sensor's returns on them: `python scripts/mesh_gallery.py [-o PNG]`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sim.assets import demo_clip_path
from sim.mesh_body import Phenotype, age_param, with_stature
from sim.preview import render_body_gallery
from sim.session import Rig

BODIES = [  # (stature m, phenotype)
    (1.48, Phenotype(gender=1.0, age=age_param(14), weight=0.35, muscle=0.4, clothing="skirt", cloth_flare=0.08,
                     hair=0.05)),
    (1.62, Phenotype(gender=1.0, age=age_param(35), weight=0.8, muscle=0.2, clothing="coat", hair=0.03)),
    (1.70, Phenotype(gender=0.0, age=age_param(17), weight=0.3, muscle=0.6, clothing="trousers", cloth_flare=0.1,
                     hair=0.02)),
    (1.78, Phenotype(gender=0.0, age=age_param(45), weight=0.95, muscle=0.5, clothing="none", hair=0.005)),
    (1.88, Phenotype(gender=0.1, age=age_param(28), weight=0.5, muscle=0.9, clothing="coat+trousers",
                     cloth_flare=0.06, hair=0.01)),
    (1.98, Phenotype(gender=0.0, age=age_param(60), weight=0.6, muscle=0.3, clothing="none", hair=0.0)),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(Path(__file__).parents[1] / "docs/mesh_bodies.png"))
    ap.add_argument("--clip", default="walk")
    args = ap.parse_args()
    rigs, frames = [], []
    for i, (s, p) in enumerate(BODIES):
        rigs.append(Rig(demo_clip_path(args.clip), seed=i, body=with_stature(p, s), room="floor", distance=3.0,
                        sensor_height=1.0, heading_deg=90.0))
        frames.append(40 + 7 * i)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    print(render_body_gallery(rigs, frames, args.output))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
