"""Rooms for the virtual LiDAR: a floor, four walls, a ceiling and a few props, all boxes.

World coordinates are the clip's (metres, y up). A random room is laid out around the two things
it must hold, the performer's area (where the clip's pelvis goes, plus arm's reach) and the
sensor, with the props (a chair, a table, a box) kept out of the performer's area and out of the
sensor's view of it (the 2D wedge from the sensor to that area), so they clutter the background
without hiding the performer.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

# (8, 3) unit cube corners and (12, 3) outward-facing triangles
_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_CUBE_TRIANGLES = np.array([
    [0, 1, 3], [0, 3, 2],  # -x
    [4, 6, 7], [4, 7, 5],  # +x
    [0, 4, 5], [0, 5, 1],  # -y
    [2, 3, 7], [2, 7, 6],  # +y
    [0, 2, 6], [0, 6, 4],  # -z
    [1, 5, 7], [1, 7, 3],  # +z
], dtype=np.int32)


@dataclass(frozen=True)
class Box:
    """An oriented box: centre (3,), size (3,) along its own x, y, z, yaw (radians) about world +y."""

    name: str
    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0

    def vertices(self) -> np.ndarray:
        """(8, 3) world corners."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return (_CORNERS * np.asarray(self.size)) @ R.T + np.asarray(self.centre)


@dataclass(frozen=True)
class Room:
    """Static geometry: boxes, and the floor height (y) they stand on."""

    boxes: tuple[Box, ...]
    floor_y: float = 0.0
    props: tuple[str, ...] = field(default=())

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Closed triangle mesh of every box: vertices (8B, 3) float64, triangles (12B, 3) int32."""
        if not self.boxes:
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32)
        verts = np.concatenate([b.vertices() for b in self.boxes])
        tris = np.concatenate([_CUBE_TRIANGLES + 8 * i for i in range(len(self.boxes))])
        return verts, tris

    def to_json(self) -> str:
        return json.dumps({
            "floor_y": self.floor_y,
            "props": list(self.props),
            "boxes": [{"name": b.name, "centre": list(b.centre), "size": list(b.size), "yaw": b.yaw}
                      for b in self.boxes],
        })

    @classmethod
    def from_json(cls, text: str) -> Room:
        d = json.loads(text)
        boxes = tuple(Box(b["name"], tuple(b["centre"]), tuple(b["size"]), float(b.get("yaw", 0.0)))
                      for b in d["boxes"])
        return cls(boxes, float(d.get("floor_y", 0.0)), tuple(d.get("props", ())))


def floor_only(centre_xz: tuple[float, float] = (0.0, 0.0), floor_y: float = 0.0, size: float = 30.0) -> Room:
    """Just a floor slab (top at floor_y): the simplest background."""
    return Room((_slab("floor", centre_xz, floor_y, size, size),), floor_y)


def _slab(name: str, centre_xz, top_y: float, sx: float, sz: float, thickness: float = 0.1) -> Box:
    return Box(name, (float(centre_xz[0]), top_y - thickness / 2, float(centre_xz[1])), (sx, thickness, sz))


def _local_box(name, room_centre, room_yaw, xz, y, size, yaw=0.0) -> Box:
    """A box placed in the room's own frame (x, z relative to its centre, yaw relative to its walls)."""
    c, s = np.cos(room_yaw), np.sin(room_yaw)
    wx = room_centre[0] + c * xz[0] + s * xz[1]
    wz = room_centre[1] - s * xz[0] + c * xz[1]
    return Box(name, (float(wx), float(y), float(wz)), tuple(float(v) for v in size), float(room_yaw + yaw))


def _prop_boxes(kind: str, rng: np.random.Generator) -> tuple[list[tuple[str, tuple, float, tuple]], float]:
    """A prop's boxes in its own frame: (name, (x, z), y centre above floor, size); and its radius."""
    parts: list[tuple[str, tuple, float, tuple]] = []
    if kind == "chair":
        w, d, h = rng.uniform(0.40, 0.50), rng.uniform(0.40, 0.50), rng.uniform(0.42, 0.48)
        parts.append(("chair_seat", (0.0, 0.0), h, (w, 0.05, d)))
        parts.append(("chair_back", (0.0, -d / 2 + 0.025), h + 0.25, (w, 0.45, 0.05)))
        for sx in (-1, 1):
            for sz in (-1, 1):
                parts.append(("chair_leg", (sx * (w / 2 - 0.03), sz * (d / 2 - 0.03)), h / 2, (0.04, h, 0.04)))
        return parts, 0.5 * np.hypot(w, d)
    if kind == "table":
        w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.6, 0.9), rng.uniform(0.70, 0.78)
        parts.append(("table_top", (0.0, 0.0), h - 0.02, (w, 0.04, d)))
        for sx in (-1, 1):
            for sz in (-1, 1):
                parts.append(("table_leg", (sx * (w / 2 - 0.05), sz * (d / 2 - 0.05)), (h - 0.04) / 2,
                              (0.05, h - 0.04, 0.05)))
        return parts, 0.5 * np.hypot(w, d)
    if kind == "box":
        s = rng.uniform(0.3, 0.6, size=3)
        parts.append(("box", (0.0, 0.0), s[1] / 2, tuple(s)))
        return parts, 0.5 * np.hypot(s[0], s[2])
    raise ValueError(f"unknown prop kind {kind!r}; known: chair, table, box")


def _dist_to_polygon(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance from point p (2,) to a convex polygon (K, 2) counter-clockwise; 0 inside."""
    edges = np.roll(poly, -1, axis=0) - poly
    rel = p - poly
    cross = edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0]
    if np.all(cross >= 0):
        return 0.0
    t = np.clip(np.einsum("ij,ij->i", rel, edges) / np.einsum("ij,ij->i", edges, edges), 0, 1)
    return float(np.min(np.linalg.norm(rel - t[:, None] * edges, axis=1)))


def random_room(
    rng: np.random.Generator,
    *,
    area_min: np.ndarray,
    area_max: np.ndarray,
    sensor_xz: np.ndarray,
    floor_y: float = 0.0,
    props: tuple[str, ...] = ("chair", "table", "box"),
    n_props: int | None = None,
) -> Room:
    """A random room holding the performer's area (x, z bounds, (2,) each) and the sensor (x, z).

    Room: 4–9 m a side (more if the area and sensor need it), walls 0.1 m thick, ceiling 2.5–3.2
    m, random orientation. Props (0–3, drawn from `props`) stand on the floor 0.3 m or more from
    the walls, outside the area grown by 0.5 m and outside the wedge from the sensor to the area.
    """
    area_min = np.asarray(area_min, dtype=np.float64)
    area_max = np.asarray(area_max, dtype=np.float64)
    sensor_xz = np.asarray(sensor_xz, dtype=np.float64)
    for name, v in (("area_min", area_min), ("area_max", area_max), ("sensor_xz", sensor_xz)):
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"random_room: {name} must be 2 finite numbers (x, z), got {v!r}")
    yaw = float(rng.uniform(-np.pi, np.pi))
    c, s = np.cos(yaw), np.sin(yaw)
    to_room = np.array([[c, -s], [s, c]])  # world (x, z) offset -> room frame, inverse of _local_box
    corners = np.array([[area_min[0], area_min[1]], [area_min[0], area_max[1]],
                        [area_max[0], area_min[1]], [area_max[0], area_max[1]], sensor_xz])
    origin = corners.mean(axis=0)
    local = (corners - origin) @ to_room.T
    margin = 0.4
    need_lo, need_hi = local.min(axis=0) - margin, local.max(axis=0) + margin
    size = np.maximum(rng.uniform(4.0, 9.0, size=2), need_hi - need_lo)
    slack = size - (need_hi - need_lo)
    lo = need_lo - rng.uniform(0, 1, size=2) * slack  # room's min corner, room frame
    centre_local = lo + size / 2
    centre = origin + to_room.T @ centre_local
    ceiling = float(rng.uniform(2.5, 3.2))
    t = 0.1
    boxes = [
        _local_box("floor", centre, yaw, (0.0, 0.0), floor_y - t / 2, (size[0] + 2 * t, t, size[1] + 2 * t)),
        _local_box("ceiling", centre, yaw, (0.0, 0.0), floor_y + ceiling + t / 2,
                   (size[0] + 2 * t, t, size[1] + 2 * t)),
    ]
    for sign in (-1, 1):
        boxes.append(_local_box("wall", centre, yaw, (sign * (size[0] + t) / 2, 0.0), floor_y + ceiling / 2,
                                (t, ceiling, size[1] + 2 * t)))
        boxes.append(_local_box("wall", centre, yaw, (0.0, sign * (size[1] + t) / 2), floor_y + ceiling / 2,
                                (size[0] + 2 * t, ceiling, t)))
    # No-go zones in world (x, z): the grown area, and the wedge sensor -> area.
    grown = np.array([area_min - 0.5, area_max + 0.5])
    wedge_pts = np.concatenate([corners, sensor_xz[None]])
    wedge = _convex_polygon(wedge_pts)
    n = int(rng.integers(0, len(props) + 1)) if n_props is None else n_props
    kinds = [props[i] for i in rng.permutation(len(props))[:n]] if props else []
    placed: list[tuple[np.ndarray, float]] = []
    chosen = []
    for kind in kinds:
        parts, radius = _prop_boxes(kind, rng)
        for _ in range(50):
            p_local = lo + radius + 0.3 + rng.uniform(0, 1, size=2) * np.maximum(size - 2 * (radius + 0.3), 0)
            p = origin + to_room.T @ p_local
            inside_area = np.all(p > grown[0] - radius) and np.all(p < grown[1] + radius)
            if inside_area or _dist_to_polygon(p, wedge) < radius + 0.2:
                continue
            if any(np.linalg.norm(p - q) < radius + r + 0.1 for q, r in placed):
                continue
            prop_yaw = float(rng.uniform(-np.pi, np.pi))
            for name, (px, pz), y, sz in parts:
                cy, sy = np.cos(prop_yaw), np.sin(prop_yaw)
                wx, wz = p[0] + cy * px + sy * pz, p[1] - sy * px + cy * pz
                boxes.append(Box(name, (float(wx), floor_y + float(y), float(wz)),
                                 tuple(float(v) for v in sz), prop_yaw))
            placed.append((p, radius))
            chosen.append(kind)
            break
    return Room(tuple(boxes), float(floor_y), tuple(chosen))


def _convex_polygon(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (K, 2) of 2D points (monotone chain)."""
    pts = sorted({(float(x), float(z)) for x, z in points})
    if len(pts) < 3:
        return np.asarray(pts)

    def half(seq):
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.asarray(lower[:-1] + upper[:-1])
