"""Frozen configs of the MOVIN network, and the joint layout of its features."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import model.records as records
from model.skeleton import BANDAI_JOINTS

# Local features cover every joint but the static `joint_Root` and the pelvis (which the global
# features carry). Body parts for the GCN's pooling, by joint name.
LOCAL_JOINTS: tuple[str, ...] = BANDAI_JOINTS[2:]
BODY_PARTS: tuple[tuple[str, ...], ...] = (
    ("Spine", "Chest", "Neck", "Head"),
    ("Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L"),
    ("Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R"),
    ("UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L"),
    ("UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"),
)
G_DIM = 17  # root position 3, rotation 6D 6, velocity 3, angular velocity 3, contacts 2
X_DIM = 15  # per joint: character position 3, local rotation 6D 6, velocity 3, angular velocity 3


@dataclass(frozen=True)
class MovinConfig:
    n_points: int = 256
    history: tuple[int, ...] = (0, 5, 10, 15, 20)  # frames back; (0,) is "without past point clouds"
    autoregressive: bool = True  # False is "without autoregression": no previous pose as condition
    sa1: tuple[int, float, int] = (64, 0.15, 16)  # centroids, radius m, neighbours
    sa2: tuple[int, float, int] = (16, 0.35, 8)
    point_channels: int = 128
    channels: int = 64  # C: every embedding and the transformer
    latent: int = 64  # Z
    gcn_channels: int = 32
    mlp_hidden: int = 256
    heads: int = 4
    layers: int = 2
    experts: int = 8
    gate_hidden: int = 256
    expert_hidden: int = 256
    # Each frame's cloud and the global features turned into its view frame (`model.viewframe`):
    # the sensor's ray to the person along +z. Off is the paper's world-heading input.
    view_frame: bool = False
    # Foot contacts predicted as logits (trained by binary cross-entropy, decoded by a sigmoid)
    # instead of normalised labels regressed by L1 (the paper's).
    contact_logits: bool = False

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> MovinConfig:
        if isinstance(data, dict):
            data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return records.from_dict(cls, data)
