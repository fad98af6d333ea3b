"""A picture of one session frame, to check a simulation by eye.

Top left: the frame in the world (background returns grey, the performer's returns red, the
ground-truth skeleton blue, the floor grid, the sensor). Top right: the room from above (walls,
props, the sensor's horizontal field of view, the pelvis path). Bottom: the range image, one pixel
per beam, the performer's beams outlined.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from formats.profiles import session_profile
from model.sensor import SensorSpec
from model.skeleton import bandai_skeleton
from sim.room import Room


def _plot_xyz(p: np.ndarray) -> np.ndarray:
    """World (x, y up, z) -> matplotlib's z-up axes (x, -z, y): a rotation, not a mirror."""
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def render_preview(session: dict, frame: int, path: str | Path, *, max_background: int = 6000,
                   mesh: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Draw session frame `frame` (0-based, counting the empty frames) to a PNG at `path`.

    mesh: the posed body (world vertices (V, 3), triangles (T, 3)) to draw under the points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from formats.session_file import SessionFile

    sf = SessionFile(session)
    n_frames = sf.n_frames
    if not 0 <= frame < n_frames:
        raise ValueError(f"preview frame {frame} out of range: the session has {n_frames} frames (0..{n_frames - 1})")
    a, b = sf.frame_slice(frame).start, sf.frame_slice(frame).stop
    s_pts = sf.frame(frame).astype(np.float64)
    fg = session["foreground"][a:b]
    beams = session["beam_index"][a:b]
    T = session["T_world_sensor"]
    g_pts = s_pts @ T[:3, :3].T + T[:3, 3]
    spec = SensorSpec.from_json(str(session["sensor"]))
    profile = session_profile(session)
    room = Room.from_json(str(session["room"]))
    floor_y = float(session["floor_y"])
    joints = session["gt_joint_positions"][frame]
    has_body = bool(np.all(np.isfinite(joints)))
    E = int(session["empty_frames"])
    roots = session["gt_root_positions"][E:]
    sensor_pos = T[:3, 3]
    centre = np.nanmean(roots, axis=0) if len(roots) else sensor_pos
    if has_body:
        centre = joints[1]

    fig = plt.figure(figsize=(13, 9.5))
    grid = fig.add_gridspec(2, 2, height_ratios=[2.2, 1], width_ratios=[1.6, 1])
    ax = fig.add_subplot(grid[0, 0], projection="3d")
    rng = np.random.default_rng(0)
    bg = np.flatnonzero(~fg)
    if len(bg) > max_background:
        bg = rng.choice(bg, max_background, replace=False)
    near = np.linalg.norm(g_pts[bg][:, [0, 2]] - centre[[0, 2]], axis=1) < 3.5
    P = _plot_xyz(g_pts[bg[near]])
    ax.scatter(P[:, 0], P[:, 1], P[:, 2], s=1, c="0.6", depthshade=False, label="background")
    if mesh is not None:
        Vm = _plot_xyz(mesh[0])
        ax.plot_trisurf(Vm[:, 0], Vm[:, 1], Vm[:, 2], triangles=mesh[1], color="wheat", alpha=0.35,
                        linewidth=0, shade=True)
    P = _plot_xyz(g_pts[fg])
    ax.scatter(P[:, 0], P[:, 1], P[:, 2], s=4, c="red", depthshade=False, label=f"performer ({len(P)})")
    if has_body:
        parents = bandai_skeleton().parents
        J = _plot_xyz(joints)
        for j, p in enumerate(parents):
            if p > 0:
                ax.plot(*zip(J[p], J[j]), c="blue", lw=2)
        ax.scatter(J[1:, 0], J[1:, 1], J[1:, 2], s=10, c="blue", depthshade=False, label="skeleton (truth)")
    r = 1.6
    gx = np.linspace(centre[0] - r, centre[0] + r, 9)
    gz = np.linspace(centre[2] - r, centre[2] + r, 9)
    for x in gx:
        L = _plot_xyz(np.array([[x, floor_y, gz[0]], [x, floor_y, gz[-1]]]))
        ax.plot(L[:, 0], L[:, 1], L[:, 2], c="0.3", lw=0.5)
    for z in gz:
        L = _plot_xyz(np.array([[gx[0], floor_y, z], [gx[-1], floor_y, z]]))
        ax.plot(L[:, 0], L[:, 1], L[:, 2], c="0.3", lw=0.5)
    C = _plot_xyz(centre)
    ax.set_xlim(C[0] - r, C[0] + r)
    ax.set_ylim(C[1] - r, C[1] + r)
    ax.set_zlim(floor_y - 0.1, floor_y + 2 * r - 0.1)
    ax.set_box_aspect((1, 1, 1))
    to_sensor = _plot_xyz(sensor_pos) - C
    ax.view_init(elev=15, azim=float(np.degrees(np.arctan2(to_sensor[1], to_sensor[0]))) + 25)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("-z (m)")
    ax.set_zlabel("y up (m)")
    ax.legend(loc="upper left", fontsize=8)
    ts = float(session["timestamps"][frame])
    what = f"clip frame {frame - E}" if frame >= E else "empty room"
    ax.set_title(f"frame {frame} (t = {ts:.2f} s, {what}): {b - a} returns, {int(fg.sum())} on the performer")

    # The room from above.
    top = fig.add_subplot(grid[0, 1])
    for box in room.boxes:
        if box.name in ("floor", "ceiling"):
            continue
        v = box.vertices()
        corners = v[[0, 1, 5, 4, 0]]  # the bottom face: -y corners in order
        colour = "0.2" if box.name == "wall" else "tab:brown"
        top.fill(corners[:, 0], corners[:, 2], color=colour, alpha=0.8 if box.name == "wall" else 0.5)
    top.plot(roots[:, 0], roots[:, 2], c="tab:blue", lw=1, label="pelvis path")
    fwd = T[:3, 0]
    yaw = np.arctan2(fwd[0], fwd[2])
    half = np.radians(spec.h_fov_deg) / 2
    for s in (-1, 1):
        d = np.array([np.sin(yaw + s * half), np.cos(yaw + s * half)])
        end = sensor_pos[[0, 2]] + 4 * d
        top.plot([sensor_pos[0], end[0]], [sensor_pos[2], end[1]], c="tab:green", lw=1)
    top.scatter([sensor_pos[0]], [sensor_pos[2]], marker="^", c="tab:green", s=60, label="sensor", zorder=3)
    if has_body:
        top.scatter(g_pts[fg][:, 0], g_pts[fg][:, 2], s=1, c="red")
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("z (m)")
    top.set_title(f"room from above; sensor {sensor_pos[1] - floor_y:.2f} m high, props: "
                  f"{', '.join(room.props) or 'none'}", fontsize=9)
    top.legend(fontsize=8, loc="best")

    ri = fig.add_subplot(grid[1, :])
    if profile.pattern == "grid":
        _range_image(fig, ri, spec, s_pts, fg, beams)
    else:
        _pattern_image(fig, ri, profile, s_pts, fg)
    fig.suptitle(f"simulated {profile.name} session (body: {body_label(json.loads(str(session['body'])))})")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def body_label(body: dict) -> str:
    """A short description of a session file's `body`."""
    if body.get("kind") == "mesh":
        from sim.mesh_body import age_years

        return (f"mesh, {body.get('stature', float('nan')):.2f} m, {'female' if body['gender'] > 0.5 else 'male'}, "
                f"{age_years(body['age']):.0f} y, weight {body['weight']:.2f}, muscle {body['muscle']:.2f}, "
                f"{body['clothing']}")
    return "original" if all(v == 1.0 for v in body.values()) else "random"


def _pattern_image(fig, ax, profile, s_pts: np.ndarray, fg: np.ndarray) -> None:
    """The frame's returns by direction (azimuth, elevation), coloured by range: the scan pattern
    as it falls on the room and the performer (outlined dots)."""
    az = np.degrees(np.arctan2(s_pts[:, 1], s_pts[:, 0]))
    el = np.degrees(np.arctan2(s_pts[:, 2], np.hypot(s_pts[:, 0], s_pts[:, 1])))
    r = np.linalg.norm(s_pts, axis=1)
    sc = ax.scatter(az[~fg], el[~fg], c=r[~fg], s=0.3, cmap="viridis", linewidths=0)
    ax.scatter(az[fg], el[fg], c="red", s=2, linewidths=0, label=f"performer ({int(fg.sum())} returns)")
    if fg.any():  # zoomed inset on the performer: the pattern's density where it matters
        inset = ax.inset_axes([0.78, 0.05, 0.2, 0.9])
        pad = 2.0
        box = (az[fg].min() - pad, az[fg].max() + pad, el[fg].min() - pad, el[fg].max() + pad)
        near = (az > box[0]) & (az < box[1]) & (el > box[2]) & (el < box[3])
        inset.scatter(az[near & ~fg], el[near & ~fg], c="0.6", s=1, linewidths=0)
        inset.scatter(az[fg], el[fg], c="red", s=3, linewidths=0)
        inset.set_xlim(box[1], box[0])
        inset.set_ylim(box[2], box[3])
        inset.set_aspect("equal")
        inset.tick_params(labelsize=6)
    ax.set_xlim(profile.h_fov_deg / 2, -profile.h_fov_deg / 2)  # the sensor's left on the left
    ax.set_ylim(min(profile.v_min_deg, -2.0) - 1, profile.v_max_deg + 1)
    ax.set_xlabel("azimuth (°, + is the sensor's left)")
    ax.set_ylabel("elevation (°)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{profile.name}: {profile.pattern} pattern, {len(s_pts)} returns this frame "
                 f"({profile.returns_per_frame} rays, {profile.rate_hz:g} Hz)", fontsize=9)
    fig.colorbar(sc, ax=ax, label="range (m)", fraction=0.02)


def _range_image(fig, ri, spec: SensorSpec, s_pts: np.ndarray, fg: np.ndarray, beams: np.ndarray) -> None:
    """One pixel per beam of a fixed grid, the performer's beams outlined."""
    img = np.full(spec.n_beams, np.nan)
    img[beams] = np.linalg.norm(s_pts, axis=1)
    mask = np.zeros(spec.n_beams)
    mask[beams[fg]] = 1
    extent = (-spec.h_fov_deg / 2, spec.h_fov_deg / 2, -spec.v_fov_deg / 2, spec.v_fov_deg / 2)
    im = ri.imshow(img.reshape(spec.rows, spec.cols), cmap="viridis", extent=extent, interpolation="nearest",
                   aspect="equal")
    if mask.any():
        az, el = np.degrees(spec.beam_angles()[0]), np.degrees(spec.beam_angles()[1])
        ri.contour(az, el, mask.reshape(spec.rows, spec.cols), levels=[0.5], colors="red", linewidths=0.8)
    ri.invert_xaxis()  # the sensor's left (+azimuth) on the left, as seen from behind it
    ri.set_xlabel("azimuth (°, + is the sensor's left)")
    ri.set_ylabel("elevation (°)")
    ri.set_title(f"range image {spec.rows} x {spec.cols} beams (the performer's beams outlined red)", fontsize=9)
    fig.colorbar(im, ax=ri, label="range (m)", fraction=0.02)



def render_body_gallery(rigs: list, frames: list[int], path: str | Path, *, cols: int = 3, dpi: int = 70) -> Path:
    """Several simulated performers side by side, each at one clip frame: its posed mesh (or capsule
    parts), the sensor's returns on it (red) and the ground-truth skeleton (blue), seen from
    beside the sensor. rigs: `sim.session.Rig`s; frames: a clip frame of each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = (len(rigs) + cols - 1) // cols
    fig = plt.figure(figsize=(3.2 * cols, 4.2 * rows))
    parents = bandai_skeleton().parents
    for i, (rig, k) in enumerate(zip(rigs, frames, strict=True)):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        ax.computed_zorder = False  # points and skeleton drawn over the surface
        V = rig.body_vertices(k)
        T = rig.placement.mount.T_world_sensor()
        scan = rig.scan_clip_frame(k, np.random.default_rng(i), rig.empty_frames + k)
        g = scan.points[scan.foreground].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        Vm, P, J = _plot_xyz(V), _plot_xyz(g), _plot_xyz(rig.g_positions[k])
        ax.plot_trisurf(Vm[:, 0], Vm[:, 1], Vm[:, 2], triangles=rig.body.triangles, color="tan", alpha=0.5,
                        linewidth=0, shade=True)
        ax.scatter(P[:, 0], P[:, 1], P[:, 2], s=1.5, c="red", depthshade=False)
        for j, p in enumerate(parents):
            if p > 0:
                ax.plot(*zip(J[p], J[j]), c="blue", lw=1.5)
        c = J[1]
        r = 0.5
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(rig.floor_y - 0.02, rig.floor_y - 0.02 + 2 * r * 2.1)
        ax.set_proj_type("ortho")
        ax.set_box_aspect((1, 1, 2.1), zoom=1.12)
        to_sensor = _plot_xyz(T[:3, 3]) - c
        ax.view_init(elev=8, azim=float(np.degrees(np.arctan2(to_sensor[1], to_sensor[0]))) + 20)
        ax.set_axis_off()
        body = json.loads(rig.shape.to_json())
        label = body_label(body) if body.get("kind") == "mesh" else "capsules"
        ax.set_title(label.replace("mesh, ", "").replace(", weight", "\nweight"), fontsize=7)
        ax.text2D(0.02, 0.02, f"{int(scan.foreground.sum())} returns", transform=ax.transAxes, fontsize=7)
    fig.suptitle(f"{rigs[0].profile.name} returns (red) on drawn bodies, ground-truth skeleton (blue)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
