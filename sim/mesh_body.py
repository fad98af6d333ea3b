"""A performer of real proportions: an Anny body (MakeHuman-derived), skinned, in loose clothes.

A `Phenotype` is a point of Anny's six shape parameters (gender, age, muscle, weight, height,
proportions, each in [0, 1]) plus what the body wears (`clothing`, `hair`). `build_mesh_body`
makes its rest mesh and the rest positions of the 21 rig joints the Bandai skeleton uses from the
asset `assets/anny_body.npz` (written once by `scripts/export_anny_body.py` from the `anny`
package; the simulator evaluates Anny's phenotype rule in numpy and never imports anny).

Rig and retargeting. Each Bandai joint is the head of one Anny bone (`JOINT_BONES` in the export
script: Hips = root, Spine = spine02, Chest = spine01, Neck = neck01, Head = head, Shoulder =
shoulder01, UpperArm = upperarm01, LowerArm = lowerarm01, Hand = wrist, UpperLeg = upperleg01,
LowerLeg = lowerleg01, Foot = foot, Toes = toe3-1); joint_Root is the pelvis dropped to the
floor. Anny's skin weights are summed onto those joints, so the 22-joint rig drives the skin.
The rest poses are aligned once per body: every bone of the Bandai standing pose is turned by
the shortest arc onto the same bone of the Anny rest mesh (the pelvis and chest by two axes:
along the spine and across the hips or shoulders), which keeps each bone's twist. The body's
skeleton (`MeshBody.skeleton`) has offsets whose bones point, in their parents' frames, exactly
where the clip's bones point, with the Anny body's lengths, so a clip's local rotations pose
the body as they posed the actor. `mesh_body_motion` is the ground truth on the body: the clip's
rotations, the body's offsets, the root path scaled by the ratio of the body's standing pelvis
height to the clip's (about the floor vertically, about the clip's mean horizontally).

Skinning: vertex v at rest position r_v goes to sum_j w_vj (R_j R0_j^T (r_v - p0_j) + p_j),
(p0_j, R0_j) the rest pose of joint j on this body and (p_j, R_j) the posed one (`MeshBody.pose`,
the same call as the capsule body's `BodyMesh.pose`). The skinned joints are the ground-truth
joints, so the target skeleton sits inside the surface the sensor sees.

Clothing is a shell over the skinned regions (the covered vertices pushed out along their rest
normals, so they keep their skin weights), plus, for skirts and coats, a flared tube hanging from
the waist whose vertices follow the pelvis and, lower down, the thigh on their side; hair is a
shell over the scalp. See docs/simulator.md for the draw.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

import model.records as records
from model.bvh import Motion
from model.kinematics import forward_kinematics
from model.pose import local_translations
from model.rotations import matrix_from_quat, quat_from_matrix
from model.skeleton import BANDAI_JOINTS, Skeleton, bandai_skeleton

ASSET = Path(__file__).parent / "assets" / "anny_body.npz"
SHAPE_LABELS = ("gender", "age", "muscle", "weight", "height", "proportions")
CLOTHING = ("none", "trousers", "skirt", "coat", "coat+trousers")
J = len(BANDAI_JOINTS)
_IDX = {n: i for i, n in enumerate(BANDAI_JOINTS)}


# ---------------------------------------------------------------------------------------------
# Anny's phenotype rule, in numpy


def _interpolation(values: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(S,) values -> (S, n) hat-function weights on increasing anchors (n,), clamped (Anny's rule)."""
    v = np.clip(values, anchors[0], anchors[-1])
    idx = np.clip(np.searchsorted(anchors, v, side="left"), 1, len(anchors) - 1)
    lo, hi = anchors[idx - 1], anchors[idx]
    alpha = (v - lo) / (hi - lo)
    out = np.zeros((len(v), len(anchors)))
    rows = np.arange(len(v))
    out[rows, idx - 1] = 1.0 - alpha
    out[rows, idx] = alpha
    return out


_FEATURES = ("age", "gender", "muscle", "weight", "height", "proportions", "cupsize", "firmness")
_RACES = ("african", "asian", "caucasian")


@dataclass(frozen=True)
class AnnyBasis:
    """Anny's phenotype blendshapes reduced to what the simulator needs.

    labels: the phenotype parameters given; variations: every phenotype variation in Anny's
    order; anchors: each interpolated feature's anchors; mask (N, n_variations): which variations
    each phenotype blendshape is a product of; coef_map (N, R): blendshape weights -> coefficients
    of the basis; template_*/basis_*: rest = template + coefficients @ basis, for the vertices
    (V, 3) and the 21 mapped joints (Hips..Toes_R)."""

    labels: tuple[str, ...]
    variations: tuple[str, ...]
    anchors: dict
    mask: np.ndarray
    coef_map: np.ndarray
    template_vertices: np.ndarray | None = None
    template_joints: np.ndarray | None = None
    basis_vertices: np.ndarray | None = None
    basis_joints: np.ndarray | None = None
    triangles: np.ndarray | None = None
    skin_weights: np.ndarray | None = None

    @classmethod
    def exact(cls, labels, variations, anchors, mask, projection) -> AnnyBasis:
        return cls(tuple(labels), tuple(variations), dict(anchors), np.asarray(mask), np.asarray(projection))

    def blend_weights(self, params: np.ndarray) -> np.ndarray:
        """(S, len(labels)) phenotype values -> (S, N) phenotype blendshape weights."""
        params = np.atleast_2d(np.asarray(params, dtype=np.float64))
        S = len(params)

        def value(label: str) -> np.ndarray:
            return params[:, self.labels.index(label)] if label in self.labels else np.full(S, 0.5)

        per = {}
        groups = {"race": list(_RACES)}
        for feature in _FEATURES:
            w = _interpolation(value(feature), np.asarray(self.anchors[feature], dtype=np.float64))
            names = [v for v in self.variations if self._group(v) == feature]
            groups[feature] = names
            per.update({n: w[:, i] for i, n in enumerate(names)})
        races = np.stack([value(r) for r in _RACES], axis=1)
        races = races / races.sum(axis=1, keepdims=True)
        per.update({r: races[:, i] for i, r in enumerate(_RACES)})
        phens = np.stack([per[v] for v in self.variations], axis=1)  # (S, n_variations)
        m = self.mask[None].astype(np.float64)
        return np.prod(phens[:, None, :] * m + (1 - m), axis=-1)

    _GROUPS = {
        "gender": ("male", "female"), "age": ("newborn", "baby", "child", "young", "old"),
        "muscle": ("minmuscle", "averagemuscle", "maxmuscle"),
        "weight": ("minweight", "averageweight", "maxweight"), "height": ("minheight", "maxheight"),
        "proportions": ("idealproportions", "uncommonproportions"),
        "cupsize": ("mincup", "averagecup", "maxcup"), "firmness": ("minfirmness", "averagefirmness", "maxfirmness"),
    }

    @classmethod
    def _group(cls, variation: str) -> str:
        for g, names in cls._GROUPS.items():
            if variation in names:
                return g
        return "race"

    def coefficients(self, params: np.ndarray) -> np.ndarray:
        return self.blend_weights(params) @ self.coef_map

    def rest(self, params) -> tuple[np.ndarray, np.ndarray]:
        """Rest vertices (V, 3) and rest joints (22, 3; joint_Root = Hips on the floor plane y = min
        vertex y) of one phenotype, in the asset's frame (y up, +z forward, +x left)."""
        c = self.coefficients(np.asarray(params, dtype=np.float64)[None])[0]
        v = self.template_vertices + np.tensordot(c, self.basis_vertices, axes=1)
        j = self.template_joints + np.tensordot(c, self.basis_joints, axes=1)
        root = j[0].copy()
        root[1] = v[:, 1].min()
        return v, np.concatenate([root[None], j])


@lru_cache(maxsize=2)
def load_basis(path: str | Path = ASSET) -> AnnyBasis:
    """The mesh-body asset (see `scripts/export_anny_body.py`), float64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh-body asset missing: {path} (run scripts/export_anny_body.py)")
    with np.load(path, allow_pickle=False) as z:
        f = {k: z[k] for k in z.files}
    anchors = {str(k): f[f"anchor_{k}"].astype(np.float64) for k in f["anchor_names"]}
    return AnnyBasis(
        tuple(str(x) for x in f["labels"]), tuple(str(x) for x in f["variations"]), anchors,
        f["mask"], f["coef_map"].astype(np.float64), f["template_vertices"].astype(np.float64),
        f["template_joints"].astype(np.float64), f["basis_vertices"].astype(np.float64),
        f["basis_joints"].astype(np.float64), f["triangles"].astype(np.int32), f["skin_weights"].astype(np.float64),
    )


# ---------------------------------------------------------------------------------------------
# Phenotypes


def age_param(years: float) -> float:
    """Anny's age parameter of an age in years. Anny's anchors are baby, child, young, old at 0,
    1/3, 2/3, 1; MakeHuman puts them at 1, 11, 25 and 90 years; linear in between."""
    y = float(years)
    if y <= 11:
        return (y - 1) / 30.0
    if y <= 25:
        return 1 / 3 + (y - 11) / 42.0
    return 2 / 3 + (y - 25) / 195.0


def age_years(param: float) -> float:
    """The inverse of `age_param`."""
    a = float(param)
    if a <= 1 / 3:
        return 1 + 30.0 * a
    if a <= 2 / 3:
        return 11 + 42.0 * (a - 1 / 3)
    return 25 + 195.0 * (a - 2 / 3)


@dataclass(frozen=True)
class Phenotype:
    """One mesh performer: Anny's shape parameters (each in [0, 1]; gender 0 male, 1 female;
    age see `age_param`), what it wears, and the hair's thickness over the scalp (m).

    clothing: one of `CLOTHING`; cloth_thickness: how far the shell stands off the skin (m);
    cloth_flare: how much wider a skirt or coat hem, or a trouser cuff, is than its top (m)."""

    gender: float = 0.5
    age: float = 0.6
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5
    clothing: str = "none"
    cloth_thickness: float = 0.015
    cloth_flare: float = 0.04
    hair: float = 0.01

    def __post_init__(self) -> None:
        for name in SHAPE_LABELS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not 0 <= v <= 1:
                raise ValueError(f"Phenotype.{name} must be a number in [0, 1], got {v!r}")
        if self.clothing not in CLOTHING:
            raise ValueError(f"Phenotype.clothing must be one of {', '.join(CLOTHING)}, got {self.clothing!r}")
        for name, hi in (("cloth_thickness", 0.08), ("cloth_flare", 0.3), ("hair", 0.1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not 0 <= v <= hi:
                raise ValueError(f"Phenotype.{name} must be a number in [0, {hi}] m, got {v!r}")

    @property
    def shape_params(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in SHAPE_LABELS], dtype=np.float64)

    def to_dict(self) -> dict:
        """The session file's `body`: kind "mesh", the fields, and the bare body's stature (m)."""
        return {"kind": "mesh", **asdict(self), "stature": round(stature(self), 4)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, data: dict) -> Phenotype:
        return records.from_dict(cls, data, ignore=("kind", "stature"))

    @classmethod
    def parse(cls, text: str) -> Phenotype:
        """`height=0.6,weight=0.7,clothing=skirt,...` (the part after `mesh:`); `stature=1.62`
        (metres) sets `height` to reach that stature with the other parameters given."""
        values: dict = {}
        stature = None
        for item in filter(None, (s.strip() for s in text.split(","))):
            if "=" not in item:
                raise ValueError(f"mesh body: expected name=value, got {item!r}")
            key, raw = (s.strip() for s in item.split("=", 1))
            if key == "clothing":
                values[key] = raw
                continue
            try:
                num = float(raw)
            except ValueError:
                raise ValueError(f"mesh body: {key}={raw!r} is not a number") from None
            if key == "stature":
                stature = num
            elif key == "age_years":
                if not 1 <= num <= 90:
                    raise ValueError(f"mesh body: age_years must be in [1, 90], got {raw}")
                values["age"] = age_param(num)
            else:
                values[key] = num
        p = cls.from_dict(values)
        if stature is not None:
            p = with_stature(p, stature)
        return p


def stature(p: Phenotype) -> float:
    """Standing height (m) of the phenotype's bare rest mesh, soles to the top of the head."""
    v, _ = load_basis().rest(p.shape_params)
    return float(v[:, 1].max() - v[:, 1].min())


def with_stature(p: Phenotype, target: float) -> Phenotype:
    """`p` with `height` set (bisection) so that its stature is `target` metres."""
    if not np.isfinite(target) or not 1.0 <= target <= 2.3:
        raise ValueError(f"stature must be in [1.0, 2.3] m, got {target!r}")
    lo, hi = 0.0, 1.0
    s_lo, s_hi = stature(_replace(p, height=lo)), stature(_replace(p, height=hi))
    if not s_lo - 1e-3 <= target <= s_hi + 1e-3:
        raise ValueError(f"stature {target:.3f} m is out of reach for this phenotype ({s_lo:.3f}-{s_hi:.3f} m)")
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if stature(_replace(p, height=mid)) < target:
            lo = mid
        else:
            hi = mid
    return _replace(p, height=round(0.5 * (lo + hi), 6))


def _replace(p: Phenotype, **kw) -> Phenotype:
    return Phenotype(**{**asdict(p), **kw})


# The draw. Training bodies: statures 1.45-2.0 m, teenagers (13-19) and adults (20-70), gender
# mostly near either end, muscle, weight and proportions uniform; half of them clothed. The
# region TEST_REGION (heavy bodies of low muscle: weight >= 0.75 and muscle <= 0.35) is held out:
# the training draw never gives one, `draw_phenotype(rng, "test")` gives only those.
STATURE_RANGE = (1.45, 2.0)
TEST_REGION = {"weight": (0.75, 1.0), "muscle": (0.0, 0.35)}
CLOTHED_SHARE = 0.5


def in_test_region(p: Phenotype) -> bool:
    return all(lo <= getattr(p, k) <= hi for k, (lo, hi) in TEST_REGION.items())


def draw_phenotype(rng: np.random.Generator, side: str = "train") -> Phenotype:
    """A random performer of the training draw (`side` "train") or of the held-out region ("test")."""
    if side not in ("train", "test"):
        raise ValueError(f"side must be 'train' or 'test', got {side!r}")
    for _ in range(200):
        u = rng.random()
        gender = float(rng.uniform(0, 0.15) if u < 0.45 else rng.uniform(0.85, 1) if u < 0.9 else rng.uniform(0, 1))
        years = float(rng.uniform(13, 20) if rng.random() < 0.25 else rng.uniform(20, 70))
        if side == "test":
            weight = float(rng.uniform(*TEST_REGION["weight"]))
            muscle = float(rng.uniform(*TEST_REGION["muscle"]))
        else:
            weight, muscle = float(rng.uniform(0, 1)), float(rng.uniform(0, 1))
        clothed = rng.random() < CLOTHED_SHARE
        clothing = str(rng.choice(CLOTHING[1:])) if clothed else "none"
        p = Phenotype(gender=gender, age=round(age_param(years), 6), muscle=muscle, weight=weight,
                      height=0.5, proportions=float(rng.uniform(0, 1)), clothing=clothing,
                      cloth_thickness=float(rng.uniform(0.01, 0.035)), cloth_flare=float(rng.uniform(0.0, 0.12)),
                      hair=float(rng.choice([0.005, rng.uniform(0.01, 0.06)])))
        target = float(rng.uniform(*STATURE_RANGE))
        try:
            p = with_stature(p, target)
        except ValueError:
            continue  # this build cannot reach that stature: draw again
        if (side == "train") == in_test_region(p):
            continue
        return p
    raise RuntimeError("draw_phenotype: no phenotype found in 200 draws")


# ---------------------------------------------------------------------------------------------
# The rig on a body


def _shortest_arc(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) taking direction u onto direction v by the shortest arc."""
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    c = float(u @ v)
    axis = np.cross(u, v)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return 2 * np.outer(perp, perp) - np.eye(3)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _frame(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Orthonormal frame (3, 3): columns primary, secondary made orthogonal to it, their cross."""
    a = primary / np.linalg.norm(primary)
    b = secondary - a * (secondary @ a)
    b /= np.linalg.norm(b)
    return np.stack([a, b, np.cross(a, b)], axis=1)


# joint -> (child along its bone, (left, right) joints across it or None)
_ALIGN = {
    "Hips": ("Spine", ("UpperLeg_L", "UpperLeg_R")), "Spine": ("Chest", None),
    "Chest": ("Neck", ("Shoulder_L", "Shoulder_R")),
    "Neck": ("Head", None),
    "Shoulder_L": ("UpperArm_L", None), "UpperArm_L": ("LowerArm_L", None), "LowerArm_L": ("Hand_L", None),
    "Shoulder_R": ("UpperArm_R", None), "UpperArm_R": ("LowerArm_R", None), "LowerArm_R": ("Hand_R", None),
    "UpperLeg_L": ("LowerLeg_L", None), "LowerLeg_L": ("Foot_L", None), "Foot_L": ("Toes_L", None),
    "UpperLeg_R": ("LowerLeg_R", None), "LowerLeg_R": ("Foot_R", None), "Foot_R": ("Toes_R", None),
}


@lru_cache(maxsize=1)
def _standing() -> tuple[np.ndarray, np.ndarray, float]:
    """The clip skeleton's standing reference pose: global rotations (J, 3, 3), positions (J, 3)
    and its pelvis height above the floor (sim/assets/reference_pose.json)."""
    from sim.body import _reference_data

    l_rot, hips_height = _reference_data()
    sk = bandai_skeleton()
    l_trans = local_translations(np.array([0.0, hips_height, 0.0]), l_rot, sk.offsets, root="origin")
    g_pos, g_rot = forward_kinematics(sk.parents, l_trans, l_rot)
    return matrix_from_quat(g_rot), g_pos, hips_height


def align_rest(rest_joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest rotations (J, 3, 3) of the Bandai standing pose turned onto the body's rest joints,
    and the body's offsets (J, 3) such that FK(offsets, those rotations) = rest_joints."""
    sk = bandai_skeleton()
    g_stand, p_stand, _ = _standing()
    R = np.empty((J, 3, 3))
    R[0] = np.eye(3)
    for j in range(1, J):
        name, p = BANDAI_JOINTS[j], sk.parents[j]
        if name in ("Foot_L", "Foot_R"):
            # the sole is flat in both rest poses: the foot keeps its rest orientation when the
            # clip stands, rather than pitching the body's ankle-to-toe line onto the actor's
            R[j] = g_stand[j]
        elif name in _ALIGN:
            child, across = _ALIGN[name]
            c = _IDX[child]
            bone_then = p_stand[c] - p_stand[j]
            bone_now = rest_joints[c] - rest_joints[j]
            if across is None:
                R[j] = _shortest_arc(bone_then, bone_now) @ g_stand[j]
            else:
                a, b = _IDX[across[0]], _IDX[across[1]]
                then = _frame(bone_then, p_stand[a] - p_stand[b])
                now = _frame(bone_now, rest_joints[a] - rest_joints[b])
                R[j] = now @ then.T @ g_stand[j]
        else:  # leaves (Head, Hand, Toes): the standing pose's local rotation
            R[j] = R[p] @ g_stand[p].T @ g_stand[j]
    offsets = np.zeros((J, 3))
    for j in range(1, J):
        p = sk.parents[j]
        offsets[j] = R[p].T @ (rest_joints[j] - rest_joints[p])
    return R, offsets


@dataclass(frozen=True)
class MeshBody:
    """A skinned performer: rest mesh, skin weights on the 22 Bandai joints, and its rig.

    rest_vertices (V, 3), triangles (T, 3) int32, skin_weights (V, J) rows sum to 1,
    rest_joints (J, 3) and rest_rotm (J, 3, 3): the rig's rest pose (the mesh's own, feet on
    y = 0); skeleton: the body's Bandai skeleton (offsets as in `align_rest`); standing_heights
    (J,): joint heights above the floor in the standing reference pose; hips_height: the pelvis
    height in that pose; phenotype: what it was built from."""

    phenotype: Phenotype
    rest_vertices: np.ndarray
    triangles: np.ndarray
    skin_weights: np.ndarray
    rest_joints: np.ndarray
    rest_rotm: np.ndarray
    skeleton: Skeleton
    standing_heights: np.ndarray
    hips_height: float
    two_sided: np.ndarray  # (T,) bool: open cloth (a skirt's tube), seen from inside as well

    deforms = True  # the mesh is skinned, not rigid parts: the LiDAR rebuilds its scene every frame

    @property
    def n_vertices(self) -> int:
        return len(self.rest_vertices)

    def skin_matrices(self, g_positions: np.ndarray, g_rotm: np.ndarray) -> np.ndarray:
        """(J, 3, 4) rest -> posed transforms of the joints."""
        A = np.einsum("jab,jcb->jac", g_rotm, self.rest_rotm)  # R_j R0_j^T
        t = g_positions - np.einsum("jab,jb->ja", A, self.rest_joints)
        return np.concatenate([A, t[:, :, None]], axis=2)

    def pose(self, g_positions: np.ndarray, g_rotm: np.ndarray) -> np.ndarray:
        """World vertices (V, 3) for one frame: g_positions (J, 3), g_rotm (J, 3, 3) of the skeleton."""
        M = (self.skin_weights @ self.skin_matrices(g_positions, g_rotm).reshape(J, 12)).reshape(-1, 3, 4)
        return np.einsum("vab,vb->va", M[:, :, :3], self.rest_vertices) + M[:, :, 3]

    def pose_naive(self, g_positions: np.ndarray, g_rotm: np.ndarray) -> np.ndarray:
        """The obviously correct version of `pose`: every vertex, every joint, one at a time."""
        out = np.zeros_like(self.rest_vertices)
        for v in range(self.n_vertices):
            for j in np.flatnonzero(self.skin_weights[v]):
                local = self.rest_rotm[j].T @ (self.rest_vertices[v] - self.rest_joints[j])
                out[v] += self.skin_weights[v, j] * (g_rotm[j] @ local + g_positions[j])
        return out

    def rest_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(g_positions, g_rotm) of the rest pose: `pose` of it gives `rest_vertices`."""
        return self.rest_joints.copy(), self.rest_rotm.copy()

    def bone_lengths(self) -> np.ndarray:
        """(J,) length of the bone from each joint's parent to it (0 for the root)."""
        return np.linalg.norm(self.skeleton.offsets, axis=1)


def _vertex_normals(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, tri[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _w(weights: np.ndarray, *names: str) -> np.ndarray:
    return weights[:, [_IDX[n] for n in names]].sum(axis=1)


_LEGS = ("UpperLeg_L", "LowerLeg_L", "UpperLeg_R", "LowerLeg_R")
_ARMS = ("UpperArm_L", "LowerArm_L", "UpperArm_R", "LowerArm_R")
_HANDS_FEET = ("Hand_L", "Hand_R", "Foot_L", "Toes_L", "Foot_R", "Toes_R")


def _dress(p: Phenotype, v: np.ndarray, tri: np.ndarray, w: np.ndarray, joints: np.ndarray):
    """Clothes and hair on the rest mesh: (vertices, triangles, skin weights), extra geometry appended."""
    normals = _vertex_normals(v, tri)
    y = v[:, 1]
    offset = np.zeros(len(v))
    waist = joints[_IDX["Hips"], 1] + 0.6 * (joints[_IDX["Spine"], 1] - joints[_IDX["Hips"], 1])
    ankle = 0.5 * (joints[_IDX["Foot_L"], 1] + joints[_IDX["Foot_R"], 1])
    knee = 0.5 * (joints[_IDX["LowerLeg_L"], 1] + joints[_IDX["LowerLeg_R"], 1])
    neck = joints[_IDX["Neck"], 1]
    bare = _w(w, *_HANDS_FEET) + _w(w, "Head")
    extra_v, extra_t, extra_w = [], [], []
    if "trousers" in p.clothing:
        legs = np.clip(_w(w, *_LEGS, "Hips") - bare, 0, 1) * (y <= waist) * (y >= ankle + 0.02)
        # baggy: the shell stands further off toward the cuffs
        frac = np.clip((waist - y) / max(waist - ankle, 1e-6), 0, 1)
        offset = np.maximum(offset, legs * (p.cloth_thickness + p.cloth_flare * frac))
    if "coat" in p.clothing:
        torso = (y >= waist - 0.05) * (y <= neck) * np.clip(1 - bare - 0.5 * _w(w, "LowerArm_L", "LowerArm_R"), 0, 1)
        sleeves = np.clip(_w(w, *_ARMS), 0, 1) * (1 - np.clip(_w(w, "Hand_L", "Hand_R"), 0, 1))
        offset = np.maximum(offset, np.maximum(torso, sleeves) * p.cloth_thickness)
    if p.clothing in ("skirt", "coat", "coat+trousers"):
        hem = knee + (0.06 if p.clothing == "skirt" else 0.0)
        tube = _hanging_tube(v, w, joints, top=waist - 0.02, bottom=hem, margin=p.cloth_thickness,
                             flare=p.cloth_flare + 0.03)
        extra_v.append(tube[0])
        extra_t.append(tube[1] + len(v))
        extra_w.append(tube[2])
    if p.hair > 0:
        head = joints[_IDX["Head"]]
        scalp = (_w(w, "Head") > 0.5) & (y > head[1] + 0.06) & ((v[:, 2] - head[2]) < 0.06 + 0.5 * (y - head[1] - 0.06))
        offset = np.where(scalp, np.maximum(offset, p.hair), offset)
    v = v + normals * offset[:, None]
    if extra_v:
        n = len(v)
        v = np.concatenate([v] + extra_v)
        tri = np.concatenate([tri] + [t for t in extra_t]).astype(np.int32)
        w = np.concatenate([w] + extra_w)
        assert len(v) == n + sum(len(e) for e in extra_v)
    return v, tri, w


def _hanging_tube(v, w, joints, *, top: float, bottom: float, margin: float, flare: float, n_around: int = 32,
                  n_down: int = 8):
    """A skirt or coat tail: rings from `top` down to `bottom`, each an ellipse around the body's
    section at its height (arms left out), `margin` off it, never narrower than the ring above,
    widening by `flare` at the hem. Skin weights: the pelvis at the top, then the thigh on the
    ring point's side, up to half at the hem."""
    trunk = _w(w, *_ARMS, "Hand_L", "Hand_R") < 0.2
    theta = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    verts, weights = [], []
    rx = rz = 0.0
    cx, cz = joints[_IDX["Hips"], 0], joints[_IDX["Hips"], 2]
    for i in range(n_down):
        f = i / (n_down - 1)
        yy = top + f * (bottom - top)
        sec = v[trunk & (np.abs(v[:, 1] - yy) < 0.03)]
        if len(sec):
            if i == 0:
                cz = 0.5 * (sec[:, 2].min() + sec[:, 2].max())
            rx = max(rx, np.abs(sec[:, 0] - cx).max() + margin)
            rz = max(rz, np.abs(sec[:, 2] - cz).max() + margin)
        ring = np.stack([cx + (rx + flare * f) * np.cos(theta), np.full(n_around, yy),
                         cz + (rz + flare * f) * np.sin(theta)], axis=1)
        verts.append(ring)
        wr = np.zeros((n_around, J))
        side = np.where(np.cos(theta) >= 0, _IDX["UpperLeg_L"], _IDX["UpperLeg_R"])
        share = 0.5 * f * np.abs(np.cos(theta)) ** 0.5
        wr[:, _IDX["Hips"]] = 1 - share
        wr[np.arange(n_around), side] = share
        weights.append(wr)
    verts = np.concatenate(verts)
    tris = []
    for i in range(n_down - 1):
        a = i * n_around + np.arange(n_around)
        b = i * n_around + (np.arange(n_around) + 1) % n_around
        c, d = a + n_around, b + n_around
        tris.append(np.stack([a, b, c], axis=1))
        tris.append(np.stack([b, d, c], axis=1))
    return verts, np.concatenate(tris).astype(np.int32), np.concatenate(weights)


@lru_cache(maxsize=16)
def build_mesh_body(p: Phenotype) -> MeshBody:
    """The skinned body of a phenotype (cached: a few bodies are reused by a dataset build)."""
    basis = load_basis()
    v, joints = basis.rest(p.shape_params)
    shift = np.array([-joints[1, 0], -v[:, 1].min(), -joints[1, 2]])  # pelvis above the origin, soles on y = 0
    v, joints = v + shift, joints + shift
    w = basis.skin_weights
    v, tri, w = _dress(p, v, basis.triangles, w, joints)
    R, offsets = align_rest(joints)
    sk = bandai_skeleton()
    offsets[1] = joints[1] - joints[0]
    skeleton = Skeleton(sk.names, sk.parents, offsets)
    two_sided = np.zeros(len(tri), dtype=bool)
    two_sided[len(basis.triangles):] = True
    body = MeshBody(p, v, tri.astype(np.int32), w, joints, R, skeleton, np.zeros(J), 0.0, two_sided)
    # the standing reference pose on this body: where its soles and joints are
    l_rot = _standing_local()
    g_pos, g_rot = forward_kinematics(sk.parents, local_translations(np.zeros(3), l_rot, offsets, root="origin"), l_rot)
    g_rotm = matrix_from_quat(g_rot)
    sole = float(body.pose(g_pos, g_rotm)[:, 1].min())
    heights = g_pos[:, 1] - sole
    object.__setattr__(body, "standing_heights", heights)
    object.__setattr__(body, "hips_height", float(heights[1]))
    return body


@lru_cache(maxsize=1)
def _standing_local() -> np.ndarray:
    from sim.body import _reference_data

    return _reference_data()[0]


# ---------------------------------------------------------------------------------------------
# Motion on a body


def mesh_body_motion(motion: Motion, body: MeshBody, *, floor_y: float = 0.0) -> Motion:
    """Ground truth on the mesh body: the clip's local rotations on the body's skeleton, the root
    (Hips, after `fold_root`) scaled by body.hips_height / the clip's standing pelvis height about
    the floor (vertically) and the clip's mean position (horizontally)."""
    from sim.body import fold_root

    folded = fold_root(motion)
    k = body.hips_height / _standing()[2]
    root = folded.l_translations[:, 1]
    centre = np.array([root[:, 0].mean(), floor_y, root[:, 2].mean()])
    root = centre + k * (root - centre)
    l_trans = local_translations(root, folded.l_rotations, body.skeleton.offsets, root="origin")
    return Motion(body.skeleton, folded.l_rotations, l_trans, motion.frame_time)


def body_from_spec(spec: str, rng: np.random.Generator) -> Phenotype:
    """`mesh` (the training draw), `mesh-test` (the held-out region) or `mesh:name=value,...`."""
    if spec == "mesh":
        return draw_phenotype(rng, "train")
    if spec == "mesh-test":
        return draw_phenotype(rng, "test")
    if spec.startswith("mesh:"):
        return Phenotype.parse(spec[5:])
    raise ValueError(f"not a mesh body: {spec!r}")


def rotations_of(g_rotm: np.ndarray) -> np.ndarray:
    return quat_from_matrix(g_rotm)
