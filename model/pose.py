"""One frame of the estimated pose, as every consumer (IK, smoothing, stream, VMC, recorder) sees it,
and the one place that says where the root translation goes.

A pose carries the pelvis' world position (``root_position``) and local rotations whose joint 0
(``joint_Root``) is the identity, so the pelvis' (``Hips``, joint 1) local rotation is global. Forward
kinematics needs local translations, and there are two ways to place ``joint_Root`` that give the
same joints 1..J-1:

- ``root="origin"``: ``joint_Root`` at the world origin and ``Hips`` carrying the world position,
  as the Bandai files and the dataset hold it (features, metrics, the simulator's ground truth);
- ``root="floor"``: ``joint_Root`` on the floor under the pelvis (where FK through ``offsets[1]``
  lands on the pelvis) and ``Hips`` at its bone offset: a root-motion root. This is the wire form:
  ``root_position`` on the pose stream (docs/protocol.md), VMC's bones, the recorder's BVH export.

``local_translations`` and ``wire_root`` are that rule for arrays (batched); ``PoseFrame`` gives
them for one frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from model.rotations import quat_apply, quat_apply_one

HIPS = 1  # the pelvis: the only child of joint_Root, it carries the global translation
RootForm = Literal["origin", "floor"]
ROOT_FORMS = ("origin", "floor")


def wire_root(root_positions: np.ndarray, rotations: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Joint 0's world position in the floor form: (..., 3) from the pelvis (..., 3), local
    rotations (..., J, 4) and offsets (..., J, 3)."""
    root = np.asarray(root_positions, dtype=np.float64)
    if root.ndim == 1:  # one frame, on the live path: the scalar rotation is ten times faster
        return root - quat_apply_one(rotations[0], offsets[HIPS])
    return root - quat_apply(np.asarray(rotations, dtype=np.float64)[..., 0, :],
                             np.asarray(offsets, dtype=np.float64)[..., HIPS, :])


def local_translations(root_positions: np.ndarray, rotations: np.ndarray, offsets: np.ndarray, *,
                       root: RootForm) -> np.ndarray:
    """FK local translations (..., J, 3) of poses: the bone offsets, with joint 0 and the pelvis
    placed by ``root`` (see the module docstring). root_positions (..., 3) pelvis, world;
    rotations (..., J, 4) local; offsets (..., J, 3) or (J, 3)."""
    root_positions = np.asarray(root_positions, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.float64)
    l_trans = np.broadcast_to(offsets, root_positions.shape[:-1] + offsets.shape[-2:]).copy()
    if root == "origin":
        l_trans[..., 0, :] = 0.0
        l_trans[..., HIPS, :] = root_positions
    elif root == "floor":
        l_trans[..., 0, :] = wire_root(root_positions, rotations, l_trans)
    else:
        raise ValueError(f"root must be one of {ROOT_FORMS}, got {root!r}")
    return l_trans


@dataclass
class PoseFrame:
    root_position: np.ndarray  # (3,) pelvis, world
    rotations: np.ndarray  # (J, 4) local xyzw; [0] identity (joint_Root), [1] the pelvis' global rotation
    offsets: np.ndarray  # (J, 3) bone offsets of the predicted body
    contacts: np.ndarray  # (2,) left, right probabilities
    positions: np.ndarray  # (J, 3) world, FK of the above

    def copy(self, **changes) -> PoseFrame:
        return replace(self, **changes)

    @property
    def wire_root(self) -> np.ndarray:
        """(3,) joint 0 on the floor under the pelvis: ``root_position`` as docs/protocol.md defines it."""
        return wire_root(self.root_position, self.rotations, self.offsets)

    def l_translations(self, root: RootForm = "floor") -> np.ndarray:
        """(J, 3) the FK local translations of this pose, joint 0 placed by ``root``."""
        return local_translations(self.root_position, self.rotations, self.offsets, root=root)


def stack_poses(poses: list[PoseFrame]) -> dict[str, np.ndarray]:
    """A list of poses -> arrays (F, ...) of each field, for the batched functions above."""
    if not poses:
        raise ValueError("stack_poses: no poses")
    return {k: np.stack([np.asarray(getattr(p, k), dtype=np.float64) for p in poses])
            for k in ("root_position", "rotations", "offsets", "contacts", "positions")}
