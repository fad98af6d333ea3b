"""The paper's evaluation metrics (MOVIN, PG 2023, section 7), tables beside the paper's, plots.

Definitions (docs/evaluation.md says the same at more length). F frames, J joints, 20 Hz.

    joint set     every joint but `joint_Root` (static at the origin) and `Hips` (the pelvis,
                  reported on its own): 20 joints of the Bandai skeleton, leaves included.
    c_ positions  joint positions in the pelvis' frame, as the authors' evaluation code computes
                  them (`compute_world_transform(fix_root=True)`: the pelvis' whole world
                  transform, rotation and translation, set to identity before forward
                  kinematics), so the facing does not enter; metres.
    h_ positions  world joint positions minus the pelvis position (the pelvis at the origin, the
                  world orientation kept): a wrong facing counts on every joint; metres.
    joint_pos_cm       mean over frames and the joint set of |c_pred - c_gt|, cm          (MJPE)
    joint_pos_heading_cm  the same with h_ positions, cm (stricter; not the paper's)     (MJPE-h)
    joint_rot_deg      mean basis-angle error of the local rotations, degrees            (MJRE)
    joint_lin_vel_cm   mean |dc_pred - dc_gt|, dc[t] = c[t] - c[t-1], cm per frame        (MJLVE)
    joint_ang_vel_deg  mean basis-angle error of W[t] = R[t] R[t-1]^T (local R), degrees per frame (MJAVE)
    jitter             mean |c[t] - 3 c[t-1] + 3 c[t-2] - c[t-3]| * fps^3 over the joint set, m/s^3
                       (`jitter_gt` the same on the ground truth; `jitter_ratio` = jitter / jitter_gt)
    pelvis_pos_cm      mean |p_pred - p_gt| of the global pelvis position, cm            (MPPE)
    pelvis_rot_deg     basis-angle error of the pelvis' global rotation, degrees         (MPRE)
    pelvis_lin_vel_cm, pelvis_ang_vel_deg   the velocity errors of the global pelvis     (MPLVE, MPAVE)
    contact_acc_pct    % of (frame, foot) where (pred prob > 0.5) == (label > 0.5)       (Cont.)
    bone_length_pct    mean over frames and bones (every joint but the root and the pelvis) of
                       | |o_pred| - |o_gt| | / |o_gt| * 100, o the bone offsets of each side's
                       body (when both give `offsets`): how well the streamed skeleton fits the
                       performer
    foot_slide_cm      mean horizontal (x, z) displacement of the predicted `Foot_L/R` joint between
                       frames t-1 and t, over the (t, foot) where the ground-truth label says planted
                       at both t-1 and t, cm per frame; `foot_slide_gt_cm` the same on the ground
                       truth (its floor), `foot_slide_pred_contact_cm` with the predicted contacts.

The basis-angle error of two rotation matrices is the mean of the angle between their first
columns (where each sends the x axis) and the angle between their second columns (the y axis), as
the authors' public evaluation code computes it. Frames whose ground truth is not finite (a
session's empty frames) or that `gt["valid"]` marks False are left out, and so is every velocity
or jitter term that needs one of them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from model.rotations import matrix_from_quat, quat_mul, quat_normalize
from model.skeleton import Skeleton, bandai_skeleton

# The paper's numbers. Table 2 lists MOVIN's pelvis linear velocity error as 2.46 and Table 3 as
# 1.50; every other MOVIN number agrees between the two. GT jitter is the paper's, on its data.
PAPER_ROWS: dict[str, dict[str, float]] = {
    "GT (paper)": {"jitter": 446.87, "jitter_ratio": 1.0},
    "MOVIN (paper, Table 2)": {
        "joint_pos_cm": 6.21, "joint_rot_deg": 10.12, "joint_lin_vel_cm": 1.89, "joint_ang_vel_deg": 2.75,
        "jitter": 871.53, "jitter_ratio": 871.53 / 446.87, "pelvis_pos_cm": 4.42, "pelvis_rot_deg": 11.64,
        "pelvis_lin_vel_cm": 2.46, "pelvis_ang_vel_deg": 4.94, "contact_acc_pct": 94.28,
    },
    "w/o past point clouds (paper, Table 3)": {
        "joint_pos_cm": 6.70, "joint_rot_deg": 11.49, "joint_lin_vel_cm": 1.95, "joint_ang_vel_deg": 2.76,
        "jitter": 919.15, "jitter_ratio": 919.15 / 446.87, "pelvis_pos_cm": 4.98, "pelvis_rot_deg": 12.03,
        "pelvis_lin_vel_cm": 1.67, "pelvis_ang_vel_deg": 6.76, "contact_acc_pct": 92.79,
    },
    "w/o autoregression (paper, Table 3)": {
        "joint_pos_cm": 6.09, "joint_rot_deg": 9.71, "joint_lin_vel_cm": 2.07, "joint_ang_vel_deg": 3.15,
        "jitter": 1118.68, "jitter_ratio": 1118.68 / 446.87, "pelvis_pos_cm": 4.45, "pelvis_rot_deg": 11.39,
        "pelvis_lin_vel_cm": 1.48, "pelvis_ang_vel_deg": 5.83, "contact_acc_pct": 94.43,
    },
}

# (key, header, format) in table order
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("joint_pos_cm", "MJPE cm", "{:.2f}"),
    ("joint_pos_heading_cm", "MJPE-h cm", "{:.2f}"),
    ("joint_rot_deg", "MJRE °", "{:.2f}"),
    ("joint_lin_vel_cm", "MJLVE cm", "{:.2f}"),
    ("joint_ang_vel_deg", "MJAVE °", "{:.2f}"),
    ("jitter", "Jitt.", "{:.2f}"),
    ("jitter_ratio", "Jitt./GT", "{:.2f}"),
    ("pelvis_pos_cm", "MPPE cm", "{:.2f}"),
    ("pelvis_rot_deg", "MPRE °", "{:.2f}"),
    ("pelvis_lin_vel_cm", "MPLVE cm", "{:.2f}"),
    ("pelvis_ang_vel_deg", "MPAVE °", "{:.2f}"),
    ("contact_acc_pct", "Cont. %", "{:.2f}"),
    ("foot_slide_cm", "slide cm", "{:.3f}"),
    ("bone_length_pct", "bone %", "{:.1f}"),
)

CM = 100.0
DEG = 180.0 / math.pi


def basis_angle_error(r_pred: np.ndarray, r_gt: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (...,) radians: mean of the x-basis and y-basis angles."""
    cos_x = np.sum(r_pred[..., :, 0] * r_gt[..., :, 0], axis=-1)
    cos_y = np.sum(r_pred[..., :, 1] * r_gt[..., :, 1], axis=-1)
    return 0.5 * (np.arccos(np.clip(cos_x, -1.0, 1.0)) + np.arccos(np.clip(cos_y, -1.0, 1.0)))


def angular_velocity_matrices(r: np.ndarray) -> np.ndarray:
    """(F, ..., 3, 3) -> (F-1, ..., 3, 3): W[t] = R[t] R[t-1]^T."""
    return r[1:] @ np.swapaxes(r[:-1], -1, -2)


def third_difference(x: np.ndarray) -> np.ndarray:
    """(F, ...) -> (F-3, ...): x[t] - 3 x[t-1] + 3 x[t-2] - x[t-3], t = 3 .. F-1."""
    return x[3:] - 3.0 * x[2:-1] + 3.0 * x[1:-2] - x[:-3]


def _global_rotation(skeleton: Skeleton, l_rot: np.ndarray, joint: int) -> np.ndarray:
    """(F, J, 4) local -> (F, 4) global rotation of one joint (its ancestors' product)."""
    chain = []
    j = joint
    while j >= 0:
        chain.append(j)
        j = int(skeleton.parents[j])
    g = l_rot[:, chain[-1]]
    for k in reversed(chain[:-1]):
        g = quat_mul(g, l_rot[:, k])
    return g


class MetricAccumulator:
    """Pools the metrics over many sequences: every mean is over all terms of all sequences.

    skeleton gives the joint names and parents (default: the Bandai skeleton); fps the frame rate
    (for jitter's units). Add sequences with `add(pred, gt)`, read with `result()`.
    """

    def __init__(self, skeleton: Skeleton | None = None, *, fps: float = 20.0, threshold: float = 0.5):
        self.skeleton = skeleton if skeleton is not None else bandai_skeleton()
        self.fps = float(fps)
        self.threshold = float(threshold)
        names = self.skeleton.names
        self.pelvis = self.skeleton.index("Hips")
        self.root = int(np.flatnonzero(self.skeleton.parents < 0)[0])
        self.joints = np.array([j for j in range(len(names)) if j not in (self.root, self.pelvis)])
        self.feet = np.array([self.skeleton.index("Foot_L"), self.skeleton.index("Foot_R")])
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._per_joint: dict[str, np.ndarray] = {}
        self._per_joint_n = 0
        self.n_frames = 0
        self.n_sequences = 0

    # -- input checks -------------------------------------------------------------------------

    def _arrays(self, d: dict, who: str) -> dict[str, np.ndarray]:
        if not isinstance(d, dict):
            raise TypeError(f"{who}: need a dict of arrays, got {type(d).__name__}")
        J = self.skeleton.n_joints
        out: dict[str, np.ndarray] = {}
        for key in ("positions", "rotations"):
            if key not in d:
                raise KeyError(f"{who}: missing {key!r} (have {sorted(d)})")
        out["positions"] = np.asarray(d["positions"], dtype=np.float64)
        out["rotations"] = np.asarray(d["rotations"], dtype=np.float64)
        F = out["positions"].shape[0] if out["positions"].ndim == 3 else -1
        if out["positions"].shape != (F, J, 3):
            raise ValueError(f"{who}: positions shape {out['positions'].shape}, need (F, {J}, 3)")
        if out["rotations"].shape != (F, J, 4):
            raise ValueError(f"{who}: rotations shape {out['rotations'].shape}, need ({F}, {J}, 4)")
        root = d.get("root_positions", d.get("root"))
        out["root"] = out["positions"][:, self.pelvis] if root is None else np.asarray(root, dtype=np.float64)
        if out["root"].shape != (F, 3):
            raise ValueError(f"{who}: root positions shape {out['root'].shape}, need ({F}, 3)")
        if d.get("offsets") is not None:
            off = np.asarray(d["offsets"], dtype=np.float64)
            out["offsets"] = np.broadcast_to(off, (F, J, 3)) if off.shape == (J, 3) else off
            if out["offsets"].shape != (F, J, 3):
                raise ValueError(f"{who}: offsets shape {off.shape}, need ({J}, 3) or ({F}, {J}, 3)")
        if d.get("contacts") is not None:
            out["contacts"] = np.asarray(d["contacts"], dtype=np.float64)
            if out["contacts"].shape != (F, 2):
                raise ValueError(f"{who}: contacts shape {out['contacts'].shape}, need ({F}, 2)")
        return out

    def _add(self, key: str, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.float64).ravel()
        self._sums[key] = self._sums.get(key, 0.0) + float(values.sum())
        self._counts[key] = self._counts.get(key, 0) + int(values.size)

    # -- one sequence -------------------------------------------------------------------------

    def add(self, pred: dict, gt: dict) -> None:
        """pred, gt: positions (F, J, 3) world, rotations (F, J, 4) local, optional root_positions
        (F, 3) (default: the pelvis' position) and contacts (F, 2) (pred: probabilities, gt:
        labels); gt may hold valid (F,) bool."""
        p, g = self._arrays(pred, "pred"), self._arrays(gt, "gt")
        F = len(g["positions"])
        if len(p["positions"]) != F:
            raise ValueError(f"pred has {len(p['positions'])} frames, gt {F}")
        valid = np.ones(F, bool) if gt.get("valid") is None else np.asarray(gt["valid"], dtype=bool)
        if valid.shape != (F,):
            raise ValueError(f"gt: valid shape {valid.shape}, need ({F},)")
        for key in ("positions", "rotations", "root"):
            valid &= np.all(np.isfinite(g[key].reshape(F, -1)), axis=1)
        for key in ("positions", "rotations", "root"):
            bad = valid & ~np.all(np.isfinite(p[key].reshape(F, -1)), axis=1)
            if bad.any():
                raise ValueError(f"pred: {key} not finite at frames {np.flatnonzero(bad)[:10].tolist()}")
        if not valid.any():
            return
        self.n_frames += int(valid.sum())
        self.n_sequences += 1
        v1 = valid[1:] & valid[:-1]  # velocity terms
        v3 = valid[3:] & valid[2:-1] & valid[1:-2] & valid[:-3]  # jitter terms
        js = self.joints

        # Rotations: local for the joints, global for the pelvis.
        r_p = matrix_from_quat(quat_normalize(p["rotations"]))  # (F, J, 3, 3)
        r_g = matrix_from_quat(quat_normalize(g["rotations"]))
        pr_p = matrix_from_quat(quat_normalize(_global_rotation(self.skeleton, p["rotations"], self.pelvis)))
        pr_g = matrix_from_quat(quat_normalize(_global_rotation(self.skeleton, g["rotations"], self.pelvis)))

        # Positions with the root fixed: the pelvis at the origin (h_), and its rotation undone too (c_).
        h_p = p["positions"] - p["positions"][:, self.pelvis : self.pelvis + 1]  # (F, J, 3)
        h_g = g["positions"] - g["positions"][:, self.pelvis : self.pelvis + 1]
        c_p = np.einsum("fba,fjb->fja", pr_p, h_p)  # R_pelvis^T h, (F, J, 3)
        c_g = np.einsum("fba,fjb->fja", pr_g, h_g)
        pos_err = np.linalg.norm(c_p - c_g, axis=-1)[:, js]  # (F, Js)
        self._add("joint_pos_cm", pos_err[valid] * CM)
        self._add("joint_pos_heading_cm", np.linalg.norm(h_p - h_g, axis=-1)[:, js][valid] * CM)
        self._add("pelvis_pos_cm", np.linalg.norm(p["root"] - g["root"], axis=-1)[valid] * CM)

        rot_err = basis_angle_error(r_p, r_g)[:, js]  # (F, Js)
        self._add("joint_rot_deg", rot_err[valid] * DEG)
        self._add("pelvis_rot_deg", basis_angle_error(pr_p, pr_g)[valid] * DEG)

        if F >= 2:
            lin = np.linalg.norm(np.diff(c_p, axis=0) - np.diff(c_g, axis=0), axis=-1)[:, js]  # (F-1, Js)
            self._add("joint_lin_vel_cm", lin[v1] * CM)
            plin = np.linalg.norm(np.diff(p["root"], axis=0) - np.diff(g["root"], axis=0), axis=-1)
            self._add("pelvis_lin_vel_cm", plin[v1] * CM)
            ang = basis_angle_error(angular_velocity_matrices(r_p), angular_velocity_matrices(r_g))[:, js]
            self._add("joint_ang_vel_deg", ang[v1] * DEG)
            pang = basis_angle_error(angular_velocity_matrices(pr_p), angular_velocity_matrices(pr_g))
            self._add("pelvis_ang_vel_deg", pang[v1] * DEG)
        if F >= 4:
            jerk = self.fps**3
            self._add("jitter", np.linalg.norm(third_difference(c_p), axis=-1)[:, js][v3] * jerk)
            self._add("jitter_gt", np.linalg.norm(third_difference(c_g), axis=-1)[:, js][v3] * jerk)

        if "offsets" in p and "offsets" in g:
            bones = np.array([j for j in range(self.skeleton.n_joints) if j not in (self.root, self.pelvis)])
            l_p = np.linalg.norm(p["offsets"][:, bones], axis=-1)  # (F, B)
            l_g = np.linalg.norm(g["offsets"][:, bones], axis=-1)
            keep = l_g > 1e-3  # end effectors with a zero offset have no length to compare
            self._add("bone_length_pct", (np.abs(l_p - l_g) / np.where(keep, l_g, 1.0) * 100.0)[valid][:, keep[0]])
        if "contacts" in p and "contacts" in g:
            hit = (p["contacts"] > self.threshold) == (g["contacts"] > self.threshold)  # (F, 2)
            self._add("contact_acc_pct", hit[valid] * 100.0)
        if "contacts" in g and F >= 2:
            planted = g["contacts"] > self.threshold
            both = planted[1:] & planted[:-1] & v1[:, None]  # (F-1, 2)
            slide_p = np.linalg.norm(np.diff(p["positions"][:, self.feet][..., [0, 2]], axis=0), axis=-1)
            slide_g = np.linalg.norm(np.diff(g["positions"][:, self.feet][..., [0, 2]], axis=0), axis=-1)
            self._add("foot_slide_cm", slide_p[both] * CM)
            self._add("foot_slide_gt_cm", slide_g[both] * CM)
            if "contacts" in p:
                planted_p = p["contacts"] > self.threshold
                both_p = planted_p[1:] & planted_p[:-1] & v1[:, None]
                self._add("foot_slide_pred_contact_cm", slide_p[both_p] * CM)

        n = int(valid.sum())
        for key, err in (("pos_cm", pos_err * CM), ("rot_deg", rot_err * DEG)):
            self._per_joint[key] = self._per_joint.get(key, 0.0) + err[valid].sum(axis=0)
        self._per_joint_n += n

    def result(self) -> dict:
        """The metrics (plain floats; NaN where nothing was measured) and per-joint errors."""
        out: dict = {}
        for key, total in self._sums.items():
            n = self._counts[key]
            out[key] = total / n if n else float("nan")
        if "jitter" in out and out.get("jitter_gt", 0.0) > 0:
            out["jitter_ratio"] = out["jitter"] / out["jitter_gt"]
        out["n_frames"] = self.n_frames
        out["n_sequences"] = self.n_sequences
        if self._per_joint_n:
            out["per_joint"] = {
                "names": [self.skeleton.names[j] for j in self.joints],
                **{k: (v / self._per_joint_n).tolist() for k, v in self._per_joint.items()},
            }
        return out


def stack_frames(frames: list) -> dict[str, np.ndarray]:
    """A list of PoseFrames (a causal run) -> the dict `compute_metrics` takes as `pred`."""
    if not frames:
        raise ValueError("stack_frames: no frames")
    return {
        "positions": np.stack([f.positions for f in frames]),  # (F, J, 3)
        "rotations": np.stack([f.rotations for f in frames]),  # (F, J, 4)
        "root_positions": np.stack([f.root_position for f in frames]),  # (F, 3)
        "contacts": np.stack([f.contacts for f in frames]),  # (F, 2)
    }


def compute_metrics(pred: dict, gt: dict, *, skeleton: Skeleton | None = None, fps: float = 20.0) -> dict:
    """The metrics of one sequence (see the module docstring); MetricAccumulator pools many."""
    acc = MetricAccumulator(skeleton, fps=fps)
    acc.add(pred, gt)
    return acc.result()


def format_table(rows: dict[str, dict], *, paper: bool = True) -> str:
    """A text table: the paper's rows (if `paper`), our ground truth's jitter, then `rows`.

    The paper's data is a real LiDAR with real people; ours is mocap through a simulated LiDAR:
    the same metrics on different data. Missing values print as "-".
    """
    table: list[tuple[str, dict]] = []
    if paper:
        table += list(PAPER_ROWS.items())
    gt_jitter = next((r["jitter_gt"] for r in rows.values() if _finite(r.get("jitter_gt"))), None)
    if gt_jitter is not None:
        table.append(("GT (ours)", {"jitter": gt_jitter, "jitter_ratio": 1.0}))
    table += list(rows.items())
    width = max([len(name) for name, _ in table] + [4])
    heads = [h for _, h, _ in COLUMNS]
    cells = [[fmt.format(r[k]) if _finite(r.get(k)) else "-" for k, _, fmt in COLUMNS] for _, r in table]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    lines = [" | ".join(["".ljust(width)] + [h.rjust(w) for h, w in zip(heads, widths, strict=True)])]
    lines.append("-+-".join(["-" * width] + ["-" * w for w in widths]))
    for (name, _), row in zip(table, cells, strict=True):
        lines.append(" | ".join([name.ljust(width)] + [c.rjust(w) for c, w in zip(row, widths, strict=True)]))
    notes = ["Paper rows: real LiDAR, real people (their test set); other rows: our data, the same metrics."]
    if paper:
        notes.append("Paper jitter units are not stated; ours are m/s^3 at 20 Hz: compare Jitt./GT.")
    return "\n".join(lines + [""] + notes)


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.floating)) and math.isfinite(float(v))


def plot_per_joint(rows: dict[str, dict], path: str | Path, *, key: str = "pos_cm") -> Path:
    """Grouped bars of the per-joint error (`pos_cm` or `rot_deg`) of each row that has one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    have = {name: r["per_joint"] for name, r in rows.items() if key in r.get("per_joint", {})}
    if not have:
        raise ValueError(f"plot_per_joint: no row has per_joint[{key!r}] (rows: {list(rows)})")
    names = next(iter(have.values()))["names"]
    x = np.arange(len(names))
    w = 0.8 / len(have)
    fig, ax = plt.subplots(figsize=(max(8, 0.5 * len(names)), 4.5))
    for i, (label, pj) in enumerate(have.items()):
        if pj["names"] != names:
            raise ValueError(f"plot_per_joint: row {label!r} has other joints than the first row")
        ax.bar(x + (i - (len(have) - 1) / 2) * w, pj[key], w, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, ha="right")
    labels = {"pos_cm": "joint position error (cm, root fixed)", "rot_deg": "local rotation error (°)"}
    ax.set_ylabel(labels.get(key, key))
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


GROUPS = {
    "arms": ("Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R"),
    "legs": ("UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"),
    "trunk": ("Spine", "Chest", "Neck", "Head"),
}


def group_errors(result: dict, key: str = "pos_cm") -> dict[str, float]:
    """Mean per-joint error of each joint group (arms, legs, trunk) from a metrics result."""
    pj = result.get("per_joint")
    if not pj or key not in pj:
        return {}
    err = dict(zip(pj["names"], pj[key]))
    return {g: float(np.mean([err[n] for n in names if n in err])) for g, names in GROUPS.items()}
