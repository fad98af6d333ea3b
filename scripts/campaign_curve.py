"""The campaign's learning curve: live validation MJPE against supervised frames and wall time.

    python scripts/campaign_curve.py [STATE.pt] [-o docs/results/campaign_curve.png]

Reads the log inside the campaign's state file (every session's part: a resume carries it on) and
the committed weights' live validation (docs/results/live_val_reference.json) as reference lines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("state", nargs="?", default=str(REPO / "model" / "weights" / "campaign-state.pt"))
    ap.add_argument("-o", "--out", default=str(REPO / "docs" / "results" / "campaign_curve.png"))
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    history = torch.load(args.state, map_location="cpu", weights_only=False)["history"]
    live = [h for h in history if "live_score" in h]
    if not live:
        raise SystemExit(f"{args.state}: no live validation in the log yet")
    ref_path = REPO / "docs" / "results" / "live_val_reference.json"
    doc = json.loads(ref_path.read_text()) if ref_path.exists() else {}
    refs = {f"{k} (8x160)": v for k, v in doc.get("rows", {}).items()}
    refs.update({f"{k} (16x200)": v for k, v in doc.get("rows_16x200", {}).items()})
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, xkey, xlabel, scale in ((axes[0], "frames_seen", "supervised frames (millions)", 1e-6),
                                    (axes[1], "wall_seconds", "training wall time (hours)", 1 / 3600)):
        x = [h[xkey] * scale for h in live]
        for key, label, style in (("live_score", "mean of both sides", "o-"),
                                  ("live_style_joint_pos_cm", "style val", "s--"),
                                  ("live_clip_joint_pos_cm", "clip val", "^--")):
            ax.plot(x, [h[key] for h in live], style, ms=4, label=label)
        for name, r in refs.items():
            ax.axhline(r["score"], color="grey", lw=0.8, ls=":")
            ax.text(x[-1], r["score"], f"{Path(name.split(' ')[0]).stem} {name.split(' ')[1]}: {r['score']:.2f} ",
                    fontsize=7, va="bottom", ha="right", color="grey")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("live MJPE (cm, authors' definition)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("campaign: cold-start live validation (8 x 160 frames a side to step 2000, then 16 x 200)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"campaign_curve: {len(live)} validations, last step {live[-1]['step']}, "
          f"best {min(h['live_score'] for h in live):.2f} cm -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
