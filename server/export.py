"""A recording's poses as BVH: resampled to a frame rate on the recording's clock, or as the
display-rate stream a live ``?rate=60`` client got (``tracker.upsample``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from formats.recording import Recording, RecordingError, read_recording


def recording_motion(rec: Recording, *, fps: float = 20.0, upsample: bool = False):
    """The recorded poses as a ``model.bvh.Motion`` sampled at ``fps`` on the recording's clock.

    ``upsample``: first turn the 20 Hz poses into the display-rate stream a live ``?rate=60``
    client got (``tracker.upsample``, causal: forecasts and blends), sampled at its own grid.

    Frame k is the pose at ``t0 + k / fps`` (t0 the first pose's timestamp), interpolated between
    the two recorded poses around it (slerp, lerp): dropped frames and moments without a person are
    bridged, and a 20 Hz stream maps one pose to one frame. The skeleton's rest offsets are the
    median of the predicted ones; every frame keeps its own translations (the root on the floor
    under the pelvis, the wire form of ``model.pose``; the pelvis; and the bones, which change while
    the body scale settles, ``model.bodyscale``), so the BVH's forward kinematics is the stream's
    (``write_bvh(positions="auto")`` gives a position channel to every joint whose bone moves).
    """
    from model.bvh import Motion
    from model.pose import local_translations, stack_poses
    from model.rotations import quat_normalize, quat_slerp, quat_unroll
    from model.skeleton import Skeleton, bandai_skeleton

    if not rec.poses:
        raise RecordingError(f"recording {str(rec.path)!r} has no poses (nobody was tracked)")
    poses = sorted(rec.poses, key=lambda p: p.timestamp)
    sk_msg = rec.skeleton or {}
    default = bandai_skeleton()
    names = tuple(sk_msg.get("joint_names", default.names))
    parents = np.asarray(sk_msg.get("parents", default.parents))
    J = len(names)
    t = np.array([p.timestamp for p in poses])  # (P,)
    if upsample:
        from tracker.upsample import display_rate_poses

        times, fast = display_rate_poses([(p.timestamp, p) for p in poses], rate_hz=fps)
        keep = [k for k, p in enumerate(fast) if p is not None]
        t = np.asarray(times)[keep]
        poses = [fast[k] for k in keep]
    arrays = stack_poses(poses)
    rot = quat_unroll(arrays["rotations"], axis=0)  # (P, J, 4)
    if rot.shape[1:] != (J, 4) or arrays["offsets"].shape[1:] != (J, 3):
        raise RecordingError(f"recording {str(rec.path)!r}: poses have {rot.shape[1:]} rotations for {J} joints")
    trans = local_translations(arrays["root_position"], rot, arrays["offsets"], root="floor")  # (P, J, 3)
    bones = np.median(arrays["offsets"], axis=0)  # (J, 3)

    n = int(np.floor((t[-1] - t[0]) * fps + 1e-6)) + 1
    grid = t[0] + np.arange(n) / fps  # (F,)
    hi = np.clip(np.searchsorted(t, grid, side="left"), 0, len(t) - 1)
    lo = np.clip(hi - 1, 0, len(t) - 1)
    exact = np.abs(t[hi] - grid) < 1e-6
    lo = np.where(exact, hi, lo)
    span = np.where(t[hi] > t[lo], t[hi] - t[lo], 1.0)
    w = np.where(exact, 0.0, np.clip((grid - t[lo]) / span, 0.0, 1.0))  # (F,)
    l_rot = quat_normalize(quat_slerp(rot[lo], rot[hi], np.broadcast_to(w[:, None], (n, J))))
    l_trans = trans[lo] * (1 - w)[:, None, None] + trans[hi] * w[:, None, None]
    end_sites = default.end_sites if names == default.names else {}
    skeleton = Skeleton(names, parents, bones, dict(end_sites))
    return Motion(skeleton, l_rot, l_trans, 1.0 / fps)


def export_bvh(recording: str | os.PathLike[str] | Recording, out: str | os.PathLike[str], *,
               fps: float = 20.0, upsample: bool = False) -> Path:
    """Write the recording's motion as BVH (centimetres, the Bandai joint names) to ``out``
    (``upsample``: the display-rate stream, ``recording_motion``)."""
    from model.bvh import write_bvh

    rec = recording if isinstance(recording, Recording) else read_recording(recording, points=False)
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    write_bvh(tmp, recording_motion(rec, fps=fps, upsample=upsample), positions="auto")
    os.replace(tmp, out)
    return out
