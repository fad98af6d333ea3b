"""Export the simulator's mesh-body asset (`sim/assets/anny_body.npz`) from the `anny` package.

Run once, by hand, where `anny` is installed (`pip install --no-deps anny==0.6.2 roma safetensors
trimesh`: its other requirements, warp-lang and requests, are not needed for this). The simulator
itself never imports anny: it reads the asset this writes, with numpy.

What it writes (all in the simulator's world frame: x left, y up, z forward, metres):

- a decimated version of Anny's default full-body mesh (quadric decimation of the mean
  phenotype's rest mesh with Open3D), each new vertex tied by barycentric coordinates to the
  nearest point of the full mesh, so every per-vertex quantity below is Anny's own, interpolated;
- a low-rank basis of the rest meshes (and of the rest positions of the rig joints the Bandai
  skeleton uses) over Anny's six default phenotype parameters: the exact phenotype blendshapes,
  projected onto the principal components of a few thousand sampled phenotypes;
- the phenotype-to-blendshape-weight tables (interpolation anchors, the mask of which
  variations each blendshape is a product of, the projection onto the compact basis), so the
  simulator evaluates Anny's own rule in numpy;
- the linear-blend skin weights, collapsed from Anny's 104 bones onto the 22 Bandai joints (each
  Anny bone onto the Bandai joint it belongs to: the nearest mapped bone at or above it).

It also checks the numpy evaluation against Anny's output at random phenotypes and prints the
largest vertex error. Data: MakeHuman assets via MPFB2 (CC0 1.0); anny code: Apache-2.0 (see
docs/simulator.md).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

# Anny (z up, -y forward, +x left) -> simulator (y up, +z forward, +x left)
ANNY_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Bandai joint -> the Anny bone whose head is that joint. joint_Root has none (the floor point).
JOINT_BONES = {
    "Hips": "root", "Spine": "spine02", "Chest": "spine01", "Neck": "neck01", "Head": "head",
    "Shoulder_L": "shoulder01.L", "UpperArm_L": "upperarm01.L", "LowerArm_L": "lowerarm01.L",
    "Hand_L": "wrist.L",
    "Shoulder_R": "shoulder01.R", "UpperArm_R": "upperarm01.R", "LowerArm_R": "lowerarm01.R",
    "Hand_R": "wrist.R",
    "UpperLeg_L": "upperleg01.L", "LowerLeg_L": "lowerleg01.L", "Foot_L": "foot.L", "Toes_L": "toe3-1.L",
    "UpperLeg_R": "upperleg01.R", "LowerLeg_R": "lowerleg01.R", "Foot_R": "foot.R", "Toes_R": "toe3-1.R",
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(Path(__file__).parent.parent / "sim/assets/anny_body.npz"))
    ap.add_argument("--triangles", type=int, default=6000, help="decimated mesh size (default 6000)")
    ap.add_argument("--samples", type=int, default=3000, help="phenotypes sampled for the basis")
    ap.add_argument("--tolerance", type=float, default=3e-4, help="max vertex error of the basis, m")
    args = ap.parse_args()

    import anny
    import open3d as o3d
    import torch
    from anny.models.phenotype import PHENOTYPE_VARIATIONS

    from model.skeleton import BANDAI_JOINTS

    torch.set_num_threads(1)
    model = anny.Anny()  # default rig, topology, phenotypes; no local changes, no facial actions
    labels = list(model.phenotype_labels)
    bone_labels = list(model.bone_labels)
    parents = [int(p) for p in model.bone_parents]
    V_full = model.template_vertices.numpy() @ ANNY_TO_WORLD.T
    faces_full = model.faces.numpy().astype(np.int64)
    B_full = model.blendshapes.numpy() @ ANNY_TO_WORLD.T  # (K, V, 3)
    H_full = model.template_bone_heads.numpy() @ ANNY_TO_WORLD.T  # (Bn, 3)
    HB_full = model.bone_heads_blendshapes.numpy() @ ANNY_TO_WORLD.T  # (K, Bn, 3)
    projection = model.phenotype_blendshape_projection.numpy()  # (N, K)
    mask = model.stacked_phenotype_blend_shapes_mask.numpy()  # (N, n_variations)
    dense_w = np.zeros((len(V_full), len(bone_labels)))
    idx, w = model.vertex_bone_indices.numpy(), model.vertex_bone_weights.numpy()
    np.add.at(dense_w, (np.repeat(np.arange(len(V_full)), idx.shape[1]), idx.ravel()), w.ravel())

    # Anny bone -> Bandai joint: the nearest mapped bone at or above it
    bone_joint = {}
    joint_of_bone = {b: BANDAI_JOINTS.index(j) for j, b in JOINT_BONES.items()}
    for b in range(len(bone_labels)):
        a = b
        while bone_labels[a] not in joint_of_bone:
            a = parents[a]
            if a < 0:
                raise SystemExit(f"bone {bone_labels[b]} has no mapped ancestor")
        bone_joint[b] = joint_of_bone[bone_labels[a]]
    W_full = np.zeros((len(V_full), len(BANDAI_JOINTS)))
    for b, j in bone_joint.items():
        W_full[:, j] += dense_w[:, b]

    # decimate the mean body; tie each new vertex to the nearest point of the full mesh
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V_full), o3d.utility.Vector3iVector(faces_full))
    dec = mesh.simplify_quadric_decimation(args.triangles)
    dec.remove_degenerate_triangles()
    dec.remove_unreferenced_vertices()
    Vd = np.asarray(dec.vertices)
    Fd = np.asarray(dec.triangles).astype(np.int32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V_full.astype(np.float32)), o3d.core.Tensor(faces_full.astype(np.uint32)))
    cp = scene.compute_closest_points(o3d.core.Tensor(Vd.astype(np.float32)))
    tri = cp["primitive_ids"].numpy().astype(np.int64)
    uv = cp["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)  # (Vd, 3)
    corners = faces_full[tri]  # (Vd, 3)

    def interp(per_vertex: np.ndarray) -> np.ndarray:  # (..., V, C) -> (..., Vd, C)
        return np.einsum("...vkc,vk->...vc", per_vertex[..., corners, :], bary)

    T_d = interp(V_full)
    B_d = interp(B_full)
    W_d = interp(W_full)
    W_d /= W_d.sum(axis=1, keepdims=True)
    jb = [bone_labels.index(JOINT_BONES[n]) for n in BANDAI_JOINTS[1:]]
    TH = H_full[jb]  # (21, 3)
    HB = HB_full[:, jb]  # (K, 21, 3)

    # phenotype -> blendshape weights, Anny's own rule (the numpy twin is sim.mesh_body)
    from sim.mesh_body import AnnyBasis

    variations = [v for group in PHENOTYPE_VARIATIONS.values() for v in group]
    anchors = {k: v.numpy() for k, v in model.anchors._buffers.items()}
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 1, (args.samples, len(labels)))
    exact = AnnyBasis.exact(labels, variations, {k: anchors[k] for k in anchors}, mask, projection)
    C = exact.coefficients(P)  # (S, K)
    D = np.concatenate([(C @ B_d.reshape(len(B_d), -1)), (C @ HB.reshape(len(HB), -1))], axis=1)
    _, s, vt = np.linalg.svd(D, full_matrices=False)  # uncentred: the basis spans the mean too
    for rank in range(4, len(s) + 1):
        basis = vt[:rank]
        recon = D @ basis.T @ basis
        err = np.abs(recon - D).reshape(len(D), -1, 3)
        if np.linalg.norm(err, axis=2).max() < args.tolerance:
            break
    # compact map: blendshape weights -> basis coefficients, i.e. projection @ B @ basis^T
    full = np.concatenate([B_d.reshape(len(B_d), -1), HB.reshape(len(HB), -1)], axis=1)  # (K, D)
    coef_map = projection @ (full @ basis.T)  # (N, rank)
    offset = np.concatenate([T_d.ravel(), TH.ravel()])
    n_v = len(T_d) * 3
    print(f"mesh: {len(V_full)} -> {len(Vd)} vertices, {len(Fd)} triangles; basis rank {rank} "
          f"(max error {np.linalg.norm(err, axis=2).max() * 1000:.3f} mm over {args.samples} phenotypes)")

    out = {
        "labels": np.array(labels),
        "variations": np.array(variations),
        "anchor_names": np.array(list(anchors)),
        **{f"anchor_{k}": v for k, v in anchors.items()},
        "mask": mask.astype(np.uint8),
        "coef_map": coef_map.astype(np.float32),
        "template_vertices": offset[:n_v].reshape(-1, 3).astype(np.float32),
        "template_joints": offset[n_v:].reshape(-1, 3).astype(np.float32),
        "basis_vertices": basis[:, :n_v].reshape(rank, -1, 3).astype(np.float32),
        "basis_joints": basis[:, n_v:].reshape(rank, -1, 3).astype(np.float32),
        "triangles": Fd,
        "skin_weights": W_d.astype(np.float32),
        "joint_bones": np.array(json.dumps(JOINT_BONES)),
        "source": np.array("anny 0.6.2, Anny() defaults; MakeHuman/MPFB2 data (CC0 1.0)"),
    }
    np.savez_compressed(args.output, **out)
    print(f"wrote {args.output} ({os.path.getsize(args.output) / 1e6:.2f} MB)")

    # check: the numpy twin against anny itself at random phenotypes (decimated by the same ties)
    from sim.mesh_body import load_basis

    mine = load_basis(args.output)
    worst_v = worst_j = 0.0
    for p in rng.uniform(0, 1, (20, len(labels))):
        with torch.no_grad():
            o = model(phenotype_kwargs={k: float(v) for k, v in zip(labels, p)})
        rv = o["rest_vertices"][0].numpy() @ ANNY_TO_WORLD.T if "rest_vertices" in o else None
        v_mine, j_mine = mine.rest(p)
        if rv is not None:
            worst_v = max(worst_v, float(np.linalg.norm(interp(rv) - v_mine, axis=1).max()))
        heads = o["rest_bone_poses"][0, :, :3, 3].numpy() @ ANNY_TO_WORLD.T if "rest_bone_poses" in o else None
        if heads is not None:
            worst_j = max(worst_j, float(np.linalg.norm(heads[jb] - j_mine[1:], axis=1).max()))
    print(f"check against anny at 20 phenotypes: max vertex error {worst_v * 1000:.3f} mm, "
          f"max joint error {worst_j * 1000:.3f} mm (outputs: {sorted(o)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
