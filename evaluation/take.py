"""Long takes: clips played back to back through one tracker, and the error against time into the take.

A live take lasts minutes; a clip lasts seconds. `movin evaluate --take SECONDS` joins a side's
clips in their order into takes of at least SECONDS (each clip re-centred on the first one's mean
place, so the performer stays where the sensor sees them; the joins are cuts, as when a person
turns away and back), simulates each take as one session on one body and runs it through one
tracker per row, with no reset in between. It reports the MJPE of each 5-second window, of the
first and the last 20 s, and the largest window against the take's MJPE: a model that drifts
grows its error with time; one that reads the points keeps it flat.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WINDOW_S = 5.0
EDGE_S = 20.0


def concat_take(paths: list[Path], fps: float = 20.0):
    """Clips -> one `model.bvh.Motion`: each clip's root path moved so its mean horizontal place is
    the first clip's, the first clip's bone offsets throughout."""
    from model.bvh import Motion, read_bvh

    motions = [read_bvh(p, fps=fps) for p in paths]
    first = motions[0]
    anchor = first.l_translations[:, 1, [0, 2]].mean(0)
    rots, trans = [], []
    for m in motions:
        t = m.l_translations.copy()
        t[:, 2:] = first.l_translations[:1, 2:]
        t[:, 1, [0, 2]] += anchor - t[:, 1, [0, 2]].mean(0)
        rots.append(m.l_rotations)
        trans.append(t)
    return Motion(first.skeleton, np.concatenate(rots), np.concatenate(trans), first.frame_time)


def takes_of(clips: list[Path], seconds: float, fps: float = 20.0, limit: int = 0) -> list[list[Path]]:
    """The clips, in order, grouped into takes of at least ``seconds`` (a shorter rest is dropped)."""
    from model.bvh import read_bvh

    takes, cur, length = [], [], 0.0
    for c in clips:
        cur.append(c)
        length += read_bvh(c, fps=fps).n_frames / fps
        if length >= seconds:
            takes.append(cur)
            cur, length = [], 0.0
            if limit and len(takes) >= limit:
                break
    return takes


def _slice(d: dict, a: int, b: int, F: int) -> dict:
    return {k: (v[a:b] if isinstance(v, np.ndarray) and v.ndim and len(v) == F else v) for k, v in d.items()}


def error_over_time(pred: dict, gt: dict, fps: float = 20.0) -> dict:
    """MJPE (the authors') per window of a take -> {"t_s", "mjpe_cm" per window, "first_cm",
    "last_cm", "take_cm", "worst_ratio"}."""
    from model.metrics import MetricAccumulator

    F = len(pred["root"])
    valid = np.isfinite(pred["root"]).all(axis=1)

    def mjpe(a: int, b: int) -> float:
        acc = MetricAccumulator(fps=fps)
        acc.add(_slice(pred, a, b, F), {**_slice(gt, a, b, F), "valid": valid[a:b]})
        return float(acc.result().get("joint_pos_cm", float("nan")))

    w, e = int(round(WINDOW_S * fps)), int(round(EDGE_S * fps))
    starts = list(range(0, F - w + 1, w))
    windows = [mjpe(s, s + w) for s in starts]
    take = mjpe(0, F)
    return {"t_s": [s / fps for s in starts], "mjpe_cm": windows, "first_cm": mjpe(0, min(e, F)),
            "last_cm": mjpe(max(0, F - e), F), "take_cm": take,
            "worst_ratio": float(np.nanmax(windows) / take) if windows and take > 0 else float("nan"),
            "seconds": F / fps}


def plot_takes(results: dict[str, list[dict]], path: str | Path) -> Path:
    """MJPE against time into the take, one line per (row, take)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for (row, takes), colour in zip(results.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        for i, r in enumerate(takes):
            ax.plot(r["t_s"], r["mjpe_cm"], "-o", ms=3, color=colour, alpha=0.8, label=row if i == 0 else None)
    ax.set_xlabel("time into the take (s)")
    ax.set_ylabel(f"MJPE per {WINDOW_S:.0f} s window (cm)")
    ax.set_title("error against time into the take")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
