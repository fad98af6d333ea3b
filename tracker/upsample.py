"""The 60 fps output: 20 Hz poses in, poses on a 60 Hz grid out, causally.

After each LiDAR frame's pose the ``Upsampler`` gives the poses of the next 1/60 s steps from a
*forecast* of that frame and the ones before it (it never waits for the next frame); when the next
frame comes, its pose takes over through a short blend, so the avatar does not snap.

The grid. The first frame after a reset anchors it: step n depicts the sensor time
``anchor + n / rate_hz``. A frame at sensor time t corrects the first step not yet given out whose
time is at least ``t - tolerance`` (a quarter of a step absorbs clock jitter); the steps before it
came from the previous forecast. A dropped sensor frame therefore changes nothing in the grid: the
forecast just runs two frames further before the next correction. Past ``max_horizon_s`` after the
newest frame the upsampler gives nothing (the person is gone, or the sensor stopped); the next frame
then continues the grid at its own step, so step times stay monotonic and on the grid.

The blend. At a correction the stream's last two steps and the new forecast disagree by an
offset ``e`` (root translation, and a rotation vector per joint) that changes by ``v`` a step. Step
c after the last step shown carries ``((1 + a c) e + c v) exp(-a c)`` of it on top of the new
forecast (``a`` = ``settle``): a critically damped return, so position and velocity stay continuous
with what was shown, and the offset is gone within a few steps.

Forecasters (``Forecaster``) see only the frames pushed so far: ``observe(key)`` then
``tangent(horizon_s)``, the root and each joint's rotation vector from the newest frame's rotation,
at a horizon after the newest frame (the upsampler blends in that tangent space and turns it into
rotations once a step). Three are here:

- ``ConstantVelocity``: root and every local rotation continue at the velocity of the last two
  frames (rotations by the exponential map of the last frame-to-frame delta);
- ``DelayedInterpolation``: no forecast, the stream runs one sensor frame late and interpolates
  between the last two frames (what a playout buffer does; ``delay_s`` says how late);
- ``LearnedForecaster``: a small MLP (``build_forecast_net``, weights in ``tracker/weights/``)
  that predicts the next six 60 Hz steps from the last four 20 Hz frames, as a correction of the
  constant-velocity forecast (it falls back to constant velocity while fewer than four evenly
  spaced frames are known).

The poses are ``model.pose.PoseFrame`` throughout (the same one every output takes); the upsampler
does not depend on which estimator made them. One thread steps one ``Upsampler``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy.special import erf

from model.kinematics import fk_positions_quats_floats, fk_tree
from model.pose import HIPS, PoseFrame
from model.rotations import (
    axis_angle_from_quat,
    matrix_from_quat,
    quat_conj,
    quat_from_axis_angle,
    quat_left_matrix,
    quat_mul_left,
    quat_normalize,
)

RATE_HZ = 60.0  # the display rate of the upsampled stream
SENSOR_HZ = 20.0  # the rate the forecasters are made for
MAX_HORIZON_S = 0.15  # forecast at most this far past the newest frame (covers one dropped frame)
SETTLE = 0.7  # how fast a correction is blended out, per 60 Hz step (chosen on validation)
METHODS = ("learned", "constant-velocity", "interpolation")
WEIGHTS = Path(__file__).resolve().parent / "weights" / "upsampler.pt"


@dataclass(frozen=True)
class KeyPose:
    """One 20 Hz pose as the forecasters see it: sensor time (s), pelvis (3,), local xyzw (J, 4),
    bone offsets (J, 3), contacts (2,)."""

    time: float
    root: np.ndarray
    rotations: np.ndarray
    offsets: np.ndarray
    contacts: np.ndarray

    @classmethod
    def of(cls, time: float, pose: PoseFrame) -> KeyPose:
        rot = quat_normalize(np.asarray(pose.rotations, dtype=np.float64))
        return cls(float(time), np.asarray(pose.root_position, dtype=np.float64), rot,
                   np.asarray(pose.offsets, dtype=np.float64), np.asarray(pose.contacts, dtype=np.float64))


def log_delta(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of q_from^-1 q_to: the delta in q_from's own frame."""
    return axis_angle_from_quat(quat_mul_left(quat_left_matrix(quat_conj(q_from)), q_to))


class Forecaster(Protocol):
    """Poses after the newest observed frame, from the observed frames only, as offsets from it:
    the rotation of joint j at a horizon is ``newest.rotations[j] * exp(u[j])``."""

    name: str
    delay_s: float  # how far the poses it gives lag the grid time (0: a forecast)
    continuous: bool  # its poses never jump at a new frame: nothing to blend

    def reset(self) -> None: ...

    def observe(self, key: KeyPose) -> None: ...

    def tangent(self, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(root (3,), rotation vectors u (J, 3)) at ``horizon_s`` after the newest frame (any
        sign: a small negative one reaches back to the steps just shown)."""
        ...


class _History:
    """The last few key poses, oldest first, and the newest frame-to-frame rotation delta."""

    continuous = False

    def __init__(self, size: int) -> None:
        self.keys: deque[KeyPose] = deque(maxlen=size)
        self._d: np.ndarray | None = None  # (J, 3) log(q0^-1 q1) of the last two frames

    def reset(self) -> None:
        self.keys.clear()
        self._d = None

    def observe(self, key: KeyPose) -> None:
        self.keys.append(key)
        self._d = log_delta(self.keys[-2].rotations, key.rotations) if len(self.keys) > 1 else None

    def _cv(self, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
        k1 = self.keys[-1]
        if self._d is None:
            return k1.root, np.zeros((len(k1.rotations), 3))
        k0 = self.keys[-2]
        s = horizon_s / max(k1.time - k0.time, 1e-3)
        return k1.root + s * (k1.root - k0.root), s * self._d


class ConstantVelocity(_History):
    """Root and local rotations continue at the velocity of the last two frames."""

    name = "constant-velocity"
    delay_s = 0.0

    def __init__(self) -> None:
        super().__init__(2)

    def tangent(self, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
        return self._cv(horizon_s)


class DelayedInterpolation(_History):
    """One sensor frame late: the pose at grid time t is the interpolation of the last two frames
    at t - delay_s (held at the newest one past it). Continuous by itself: nothing to blend."""

    name = "interpolation"
    continuous = True

    def __init__(self, delay_s: float = 1.0 / SENSOR_HZ) -> None:
        super().__init__(2)
        self.delay_s = float(delay_s)

    def tangent(self, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
        k1 = self.keys[-1]
        if self._d is None:
            return k1.root, np.zeros((len(k1.rotations), 3))
        k0 = self.keys[-2]
        dt = max(k1.time - k0.time, 1e-3)
        u = min(max((k1.time + horizon_s - self.delay_s - k0.time) / dt, 0.0), 1.0)
        # slerp(q0, q1, u) = q1 exp((u - 1) d)
        return k0.root + u * (k1.root - k0.root), (u - 1.0) * self._d


# ---------------------------------------------------------------------------------------------
# The learned forecaster


@dataclass(frozen=True)
class ForecastConfig:
    n_joints: int = 22
    past: int = 4  # 20 Hz frames it sees (the newest and three before)
    steps: int = 6  # 60 Hz steps it predicts after the newest frame (two sensor frames)
    hidden: int = 256
    sensor_hz: float = SENSOR_HZ
    rate_hz: float = RATE_HZ

    @property
    def n_in(self) -> int:
        # per older frame: a rotation vector per moving joint and the root's displacement;
        # the newest frame's local rotations (6D) and the pelvis height
        moving = self.n_joints - 1
        return (self.past - 1) * (moving * 3 + 3) + moving * 6 + 1

    @property
    def n_out(self) -> int:
        return self.steps * ((self.n_joints - 1) * 3 + 3)


def _headings(m_pelvis: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations about +y that face each pelvis' forward (+z) direction, from its
    (B, 3, 3) rotation matrix."""
    fwd = m_pelvis[:, :, 2]
    yaw = np.arctan2(fwd[:, 0], fwd[:, 2])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def forecast_features(times: np.ndarray, roots: np.ndarray, rotations: np.ndarray, cfg: ForecastConfig
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Network inputs of B windows of ``cfg.past`` frames (oldest first): times (B, P), pelvis
    (B, P, 3), local rotations (B, P, J, 4) -> x (B, n_in); the constant-velocity base of every
    predicted step, (B, steps, J-1, 3) rotation vectors from the newest frame's rotations and
    (B, steps, 3) root displacements in its heading frame; and that frame R (B, 3, 3)."""
    B = times.shape[0]
    rot1 = rotations[:, -1, 1:]  # (B, J-1, 4)
    m1 = matrix_from_quat(rot1)  # (B, J-1, 3, 3)
    R = _headings(m1[:, 0])  # (B, 3, 3) heading -> world
    inv1 = quat_left_matrix(quat_conj(rot1))[:, None]  # (B, 1, J-1, 4, 4)
    deltas = axis_angle_from_quat(quat_mul_left(inv1, rotations[:, :-1, 1:]))  # (B, P-1, J-1, 3)
    disp = np.einsum("bji,bpj->bpi", R, roots[:, :-1] - roots[:, -1:])  # (B, P-1, 3) R^T d
    sixd = m1[..., :, :2].reshape(B, -1)  # (B, (J-1)*6)
    x = np.concatenate([np.concatenate([deltas.reshape(B, cfg.past - 1, -1), disp], -1).reshape(B, -1),
                        sixd, roots[:, -1, 1:2]], axis=-1)
    dt = np.maximum(times[:, -1] - times[:, -2], 1e-3)  # (B,)
    s = np.arange(1, cfg.steps + 1)[None] / cfg.rate_hz / dt[:, None]  # (B, steps)
    v_rot = -deltas[:, -1]  # (B, J-1, 3): log(q0^-1 q1) = -log(q1^-1 q0)
    v_root = np.einsum("bji,bj->bi", R, roots[:, -1] - roots[:, -2])  # (B, 3)
    return x, s[..., None, None] * v_rot[:, None], s[..., None] * v_root[:, None], R


def build_forecast_net(cfg: ForecastConfig):
    """The MLP: (B, n_in) normalised -> (B, n_out) normalised corrections of the CV forecast."""
    import torch
    from torch import nn

    net = nn.Sequential(
        nn.Linear(cfg.n_in, cfg.hidden), nn.GELU(),
        nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(),
        nn.Linear(cfg.hidden, cfg.n_out),
    )
    with torch.no_grad():  # start at the constant-velocity forecast
        net[-1].weight.mul_(0.01)
        net[-1].bias.zero_()
    return net


class LearnedForecaster(_History):
    """The constant-velocity forecast corrected by an MLP (``build_forecast_net``), rebuilt from a
    checkpoint alone (config, weights, normalisation statistics)."""

    name = "learned"
    delay_s = 0.0

    def __init__(self, checkpoint: str | Path | None = None) -> None:
        path = Path(checkpoint) if checkpoint is not None else WEIGHTS
        if not path.is_file():
            raise FileNotFoundError(f"no upsampler weights at {str(path)!r}")
        loaded = _load_forecast(str(path.resolve()), path.stat().st_mtime_ns)
        self.cfg, self.net, self._layers, self.x_mean, self.x_std, self.y_std = loaded
        super().__init__(self.cfg.past)
        self._cached: tuple[np.ndarray, np.ndarray] | None = None  # (steps+1, J, 4), (steps+1, 3)

    def reset(self) -> None:
        super().reset()
        self._cached = None

    def observe(self, key: KeyPose) -> None:
        super().observe(key)
        self._cached = None

    def forward(self, xn: np.ndarray) -> np.ndarray:
        """The network on one normalised input (n_in,) -> (n_out,), float32, exact GELU."""
        h = xn
        for i, (w, b) in enumerate(self._layers):
            h = h @ w + b
            if i < len(self._layers) - 1:
                h = 0.5 * h * (1.0 + erf(h * np.float32(1.0 / math.sqrt(2.0))))
        return h

    def _even(self) -> bool:
        keys = self.keys
        if len(keys) < self.cfg.past:
            return False
        period = 1.0 / self.cfg.sensor_hz
        return all(abs(keys[i + 1].time - keys[i].time - period) < 0.25 * period for i in range(len(keys) - 1))

    def _trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation vectors (steps+1, J, 3) from the newest frame's rotations and roots (steps+1, 3)
        at 0, 1, ... steps grid steps."""
        if self._cached is None:
            keys = list(self.keys)
            k1 = keys[-1]
            x, base_rot, base_root, R = forecast_features(
                np.array([[k.time for k in keys]]), np.stack([k.root for k in keys])[None],
                np.stack([k.rotations for k in keys])[None], self.cfg)
            y = self.forward(((x[0] - self.x_mean) / self.x_std).astype(np.float32))
            y = (y * self.y_std).reshape(self.cfg.steps, -1)  # (steps, (J-1)*3 + 3)
            moving = self.cfg.n_joints - 1
            us = np.zeros((self.cfg.steps + 1, self.cfg.n_joints, 3))
            us[1:, 1:] = base_rot[0] + y[:, : moving * 3].reshape(self.cfg.steps, moving, 3)
            roots = np.vstack([k1.root, k1.root + (base_root[0] + y[:, moving * 3:]) @ R[0].T])
            self._cached = (us, roots)
        return self._cached

    def tangent(self, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
        if horizon_s < 0.0 or not self._even():
            return self._cv(horizon_s)
        us, roots = self._trajectory()
        u = horizon_s * self.cfg.rate_hz  # in grid steps
        if u >= self.cfg.steps:  # past what it was trained for: continue the last predicted step's velocity
            extra = u - self.cfg.steps
            return roots[-1] + extra * (roots[-1] - roots[-2]), us[-1] + extra * (us[-1] - us[-2])
        i = int(u)
        f = u - i
        if f < 1e-9:
            return roots[i], us[i]
        return roots[i] + f * (roots[i + 1] - roots[i]), us[i] + f * (us[i + 1] - us[i])


@lru_cache(maxsize=4)
def _load_forecast(path: str, mtime_ns: int) -> tuple:
    """A checkpoint, read once per file version: every sensor's stream shares it (read-only), and a
    new stream does not wait for torch to load it again."""
    import torch

    ck = torch.load(path, map_location="cpu", weights_only=False)
    cfg = ForecastConfig(**ck["config"])
    net = build_forecast_net(cfg)
    net.load_state_dict(ck["state_dict"])
    net.eval()
    # batch 1 runs faster as numpy matmuls than through torch's dispatch (the same float32 math)
    layers = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
              for m in net if isinstance(m, torch.nn.Linear)]
    return (cfg, net, layers, np.asarray(ck["x_mean"], dtype=np.float32),
            np.asarray(ck["x_std"], dtype=np.float32), np.asarray(ck["y_std"], dtype=np.float32))


def make_forecaster(method: str, checkpoint: str | Path | None = None) -> Forecaster:
    if method == "learned":
        return LearnedForecaster(checkpoint)
    if method == "constant-velocity":
        return ConstantVelocity()
    if method == "interpolation":
        return DelayedInterpolation()
    raise ValueError(f"upsampler method must be one of {', '.join(METHODS)}, got {method!r}")


# ---------------------------------------------------------------------------------------------
# The upsampler


@dataclass(frozen=True)
class UpsampledPose:
    """One step of the 60 Hz stream."""

    step: int  # grid index since the anchor
    time: float  # sensor time (s) the pose depicts: anchor + step / rate_hz - delay
    source_time: float  # sensor time of the newest frame it was made from
    horizon_s: float  # grid time - source_time (0 at a frame's own step)
    corrected: bool  # the first step made from a new frame
    blend: float  # share of the last correction's error still in this pose
    pose: PoseFrame

    @property
    def predicted(self) -> bool:
        """Not exactly a frame's own pose: a forecast, a blend or a delayed interpolation."""
        return self.horizon_s > 1e-9 or self.blend > 0.0 or self.time != self.source_time


class Upsampler:
    """20 Hz ``PoseFrame``s in (``push``), 60 Hz ones out (``next``); see the module docstring."""

    def __init__(self, forecaster: Forecaster, parents: np.ndarray, *, rate_hz: float = RATE_HZ,
                 settle: float = SETTLE, max_horizon_s: float = MAX_HORIZON_S) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 1000.0):
            raise ValueError(f"Upsampler: rate_hz must be within 1..1000, got {rate_hz!r}")
        if not (math.isfinite(settle) and 0.1 <= settle <= 20.0):
            raise ValueError(f"Upsampler: settle must be within 0.1..20 (per step), got {settle!r}")
        if not (math.isfinite(max_horizon_s) and 0.0 < max_horizon_s <= 2.0):
            raise ValueError(f"Upsampler: max_horizon_s must be within (0, 2] s, got {max_horizon_s!r}")
        self.forecaster = forecaster
        self.parents = np.asarray(parents)
        if self.parents[HIPS] != 0 or self.parents[0] != -1:
            raise ValueError("Upsampler: needs joint 0 as the root and joint 1 (the pelvis) as its child")
        self._tree = fk_tree(self.parents)
        self.rate_hz = float(rate_hz)
        self.settle = float(settle)
        self._decay = math.exp(-self.settle)
        self.max_horizon_s = float(max_horizon_s)
        self.tolerance = 0.25 / self.rate_hz
        self.reset()

    def reset(self) -> None:
        self.forecaster.reset()
        self._anchor: float | None = None
        self._n = 0  # the next grid step to give out
        self._last: KeyPose | None = None
        # the correction being blended out: step it was measured at, offset and its change per step
        # (root (3,), rotation vectors (J, 3) in the new forecast's frame)
        self._err: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._shown_hist: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=2)  # (step, root, rot)
        self._fresh = False  # the next step is a correction
        self._left: np.ndarray | None = None  # (J, 4, 4) left products by the newest frame's rotations

    @property
    def anchor(self) -> float | None:
        return self._anchor

    def grid_time(self, n: int) -> float:
        assert self._anchor is not None
        return self._anchor + n / self.rate_hz

    def next_time(self) -> float | None:
        """The grid time of the next step, or None before the first frame."""
        if self._last is None:
            return None
        return self.grid_time(self._n)

    def expired(self) -> bool:
        """The next step lies past ``max_horizon_s`` after the newest frame (nothing to give out)."""
        return self._last is None or self.grid_time(self._n) - self._last.time > self.max_horizon_s + 1e-9

    def push(self, time: float, pose: PoseFrame) -> None:
        """A new frame's pose (sensor time, s). Times must increase; a smaller one starts afresh."""
        t = float(time)
        if not math.isfinite(t):
            raise ValueError(f"Upsampler.push: time must be finite, got {time!r}")
        if self._last is not None and t <= self._last.time:
            self.reset()
        key = KeyPose.of(t, pose)
        if self._anchor is None:
            self._anchor, self._n = t, 0
        else:
            first = int(math.ceil((t - self.tolerance - self._anchor) * self.rate_hz - 1e-9))
            self._n = max(self._n, first)
        self.forecaster.observe(key)
        self._last, self._fresh = key, True
        self._left = quat_left_matrix(key.rotations)  # q1 * p for every joint
        self._err = None
        hist = [h for h in self._shown_hist if self._n - h[0] <= 3]  # shown just before this step
        if len(hist) == 2 and not self.forecaster.continuous:
            inv = quat_left_matrix(quat_conj(key.rotations))
            errs = []
            for m, root, rot in hist:
                n_root, n_u = self.forecaster.tangent(self.grid_time(m) - t)
                errs.append((root - n_root, axis_angle_from_quat(quat_mul_left(inv, rot)) - n_u))
            (m0, _, _), (m1, _, _) = hist
            gap = max(m1 - m0, 1)
            (r0, u0), (r1, u1) = errs
            self._err = (m1, r1, u1, (r1 - r0) / gap, (u1 - u0) / gap)

    def _weights(self, n: int) -> tuple[float, float]:
        """Shares of the correction's offset and of its per-step change left at step n."""
        if self._err is None:
            return 0.0, 0.0
        c = n - self._err[0]  # steps since the last step shown before the correction
        d = self._decay ** c
        return (1.0 + self.settle * c) * d, c * d

    def _shown(self, n: int) -> tuple[np.ndarray, np.ndarray, float]:
        """What the stream shows at step n: the forecast, plus what is left of the correction
        (critically damped: position and velocity continuous with the steps before it)."""
        assert self._last is not None
        root, u = self.forecaster.tangent(self.grid_time(n) - self._last.time)
        w_e, w_v = self._weights(n)
        if max(w_e, w_v) > 1e-3:
            assert self._err is not None
            _, e_root, e_u, v_root, v_u = self._err
            root = root + w_e * e_root + w_v * v_root
            u = u + w_e * e_u + w_v * v_u
        else:
            w_e = 0.0
        return root, quat_mul_left(self._left, quat_from_axis_angle(u)), w_e

    def next(self) -> UpsampledPose | None:
        """The next grid step, or None when it lies past ``max_horizon_s`` after the newest frame."""
        if self.expired():
            return None
        assert self._last is not None
        n = self._n
        tau = self.grid_time(n)
        root, rot, weight = self._shown(n)
        key = self._last
        l_trans = key.offsets.copy()
        l_trans[0] = 0.0
        l_trans[HIPS] = root  # joint_Root at the origin, the pelvis carrying the world position
        positions = np.array(fk_positions_quats_floats(self._tree, l_trans.tolist(), rot.tolist()))
        pose = PoseFrame(root, rot, key.offsets, key.contacts, positions)
        out = UpsampledPose(n, tau - self.forecaster.delay_s, key.time, max(tau - key.time, 0.0), self._fresh,
                            weight, pose)
        self._shown_hist.append((n, root, rot))
        self._n += 1
        self._fresh = False
        return out

    def steps_before(self, time: float) -> Iterator[UpsampledPose]:
        """The steps still to give out whose grid time is before ``time`` (minus the tolerance):
        what the stream shows up to a frame at ``time``, before that frame is pushed."""
        while self._last is not None and self.grid_time(self._n) < time - self.tolerance:
            step = self.next()
            if step is None:
                return
            yield step


def make_upsampler(method: str = "learned", parents: np.ndarray | None = None, *, checkpoint: str | Path | None = None,
                   **options: float) -> Upsampler:
    """The shipped upsampler (``method``: learned, constant-velocity or interpolation)."""
    if parents is None:
        from model.skeleton import bandai_skeleton

        parents = bandai_skeleton().parents
    return Upsampler(make_forecaster(method, checkpoint), parents, **options)


DEFAULT_METHOD = "learned" if WEIGHTS.is_file() else "constant-velocity"


def upsample_poses(upsampler: Upsampler, frames: Iterable[tuple[float, PoseFrame | None]], *,
                   tail_s: float = 1.0 / SENSOR_HZ) -> list[UpsampledPose]:
    """The 60 Hz stream of a sequence of (sensor time, pose or None), as a live stream gives it
    when every frame arrives on time: the forecast steps before each frame, then its corrected
    step; after the last frame the forecast runs on for ``tail_s``. A None pose (no person, a
    dropped frame) pushes nothing."""
    out: list[UpsampledPose] = []
    last_t: float | None = None
    for t, pose in frames:
        if pose is None:
            continue
        out.extend(upsampler.steps_before(t))
        upsampler.push(t, pose)
        step = upsampler.next()
        if step is not None:
            out.append(step)
        last_t = t
    if last_t is not None:
        out.extend(upsampler.steps_before(last_t + tail_s))
    return out


def display_rate_poses(frames: Iterable[tuple[float, PoseFrame | None]], *, method: str | None = None,
                       rate_hz: float = RATE_HZ) -> tuple[list[float], list[PoseFrame | None]]:
    """A sequence's 60 Hz stream on its grid from the first pose: (step times, poses), with None
    where the stream had nothing (past the forecast horizon without a frame). ``movin infer --rate``
    and a recording's export at 60 Hz use it: the live stream's causal path."""
    up = make_upsampler(method or DEFAULT_METHOD, rate_hz=rate_hz)
    steps = upsample_poses(up, frames)
    if not steps:
        return [], []
    n = steps[-1].step + 1
    poses: list[PoseFrame | None] = [None] * n
    for st in steps:
        poses[st.step] = st.pose
    anchor = up.anchor
    assert anchor is not None
    return [anchor + k / up.rate_hz - up.forecaster.delay_s for k in range(n)], poses
