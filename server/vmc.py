"""VMC protocol output: the live pose as OSC bundles over UDP, for avatar apps.

What a receiver (EVMC4U in Unity, VSeeFace, Warudo, VNyan, VMC4B in Blender) gets per frame:

- ``/VMC/Ext/Root/Pos``  s "root", f px py pz qx qy qz qw: the avatar root, the world origin
  (identity): the global translation rides on the Hips bone, as VirtualMotionCapture sends it;
- ``/VMC/Ext/Bone/Pos``  s NAME, f px py pz qx qy qz qw, one per Unity ``HumanBodyBones`` the
  Bandai skeleton maps to (21 bones, ``BONE_MAP``): local position and local rotation of the bone
  in an avatar whose rest pose is a T-pose with every rest rotation identity (``retarget``);
- ``/VMC/Ext/T``  f seconds since the sender started;
- ``/VMC/Ext/OK``  f 1.0 (the model is loaded). The VMC spec types it ``int``; the project sends
  every value as a 32-bit float (DESIGN.md). ``ok_type="i"`` sends the spec's int instead, for
  receivers that cast it (EVMC4U's ``(int)values[0]``); see docs/vmc.md.

Everything is in Unity space (left-handed, y up, metres): position (x, y, z) -> (-x, y, z),
quaternion (x, y, z, w) -> (x, -y, -z, w) (``to_unity``, the only place the server converts).
A frame is split over as many bundles as it takes to keep every datagram under
``MAX_DATAGRAM`` bytes (two for the 21 bones).

Several people: ``movin serve --vmc HOST:PORT,HOST:PORT2,...`` sends the first person of each
frame (the lowest id tracked) to the first destination, the second to the second, and so on
(``VmcSender(person=k)``); one destination gets the first person, as with one person.

``VmcSender.offer`` runs on the pipeline thread: it only puts the newest pose into a one-slot
mailbox (``formats.queues.DropQueue(1)``: an older pose not yet sent is replaced and counted in
``dropped``); encoding and
``sendto`` run on the sender's own thread, so a slow or absent receiver never stalls the pipeline.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from formats.queues import DropQueue
from model.pose import PoseFrame
from model.rotations import quat_apply, quat_inv, quat_mul
from model.skeleton import BANDAI_JOINTS, bandai_skeleton, bandai_tpose_rotations

if TYPE_CHECKING:
    from server.display import DisplayStreams
    from server.hub import FrameResult, Hub, Subscription

log = logging.getLogger(__name__)

DEFAULT_PORT = 39539
MAX_DATAGRAM = 1400  # bytes of UDP payload; under a 1500-byte Ethernet MTU with IP/UDP headers

# Bandai joint -> Unity HumanBodyBones. joint_Root (static at the origin) has no humanoid bone.
BONE_MAP: dict[str, str] = {
    "Hips": "Hips", "Spine": "Spine", "Chest": "Chest", "Neck": "Neck", "Head": "Head",
    "Shoulder_L": "LeftShoulder", "UpperArm_L": "LeftUpperArm", "LowerArm_L": "LeftLowerArm",
    "Hand_L": "LeftHand",
    "Shoulder_R": "RightShoulder", "UpperArm_R": "RightUpperArm", "LowerArm_R": "RightLowerArm",
    "Hand_R": "RightHand",
    "UpperLeg_L": "LeftUpperLeg", "LowerLeg_L": "LeftLowerLeg", "Foot_L": "LeftFoot", "Toes_L": "LeftToes",
    "UpperLeg_R": "RightUpperLeg", "LowerLeg_R": "RightLowerLeg", "Foot_R": "RightFoot", "Toes_R": "RightToes",
}
_HIPS = BANDAI_JOINTS.index("Hips")
_MAPPED = np.array([BANDAI_JOINTS.index(n) for n in BONE_MAP], dtype=np.int64)  # (21,) Bandai indices


def to_unity(position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (right-handed, y up) -> Unity (left-handed, y up): mirror x. (..., 3), (..., 4) xyzw."""
    p = np.array(position, dtype=np.float64)
    q = np.array(rotation, dtype=np.float64)
    p[..., 0] *= -1.0
    q[..., 1] *= -1.0
    q[..., 2] *= -1.0
    return p, q


def _global_rotations(parents: np.ndarray, l_rotations: np.ndarray) -> np.ndarray:
    """(J, 4) local -> (J, 4) global; rotations only."""
    g = np.empty_like(l_rotations)
    for j, p in enumerate(parents):
        g[j] = l_rotations[j] if p < 0 else quat_mul(g[p], l_rotations[j])
    return g


@dataclass(frozen=True)
class Retarget:
    """Bandai local rotations -> local rotations of an avatar whose T-pose has identity rest rotations.

    With G the Bandai global rotations and G_T those of its T-pose, the avatar's bone j has the
    global rotation N_j = G_j G_T,j^-1 (the rotation from the T-pose to now), so its local rotation is
    n_j = N_p^-1 N_j (p the parent) and its local position is G_T,p offset_j: in the T-pose the
    avatar's frames are all world-aligned. N's FK reproduces the Bandai FK (see tests).
    """

    parents: np.ndarray  # (J,)
    g_tpose: np.ndarray  # (J, 4) global rotations of the T-pose

    @classmethod
    def bandai(cls) -> Retarget:
        sk = bandai_skeleton()
        return cls(sk.parents, _global_rotations(sk.parents, bandai_tpose_rotations()))

    def apply(self, l_rotations: np.ndarray, offsets: np.ndarray,
              hips_position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (positions (B, 3), rotations (B, 4)) local, world space, for the B = 21 mapped bones.

        l_rotations (J, 4) Bandai local; offsets (J, 3) bone offsets, metres; hips_position (3,) world.
        The Hips bone's position and rotation are relative to the root (the world origin).
        """
        g_rot = _global_rotations(self.parents, np.asarray(l_rotations, dtype=np.float64))
        n_glob = quat_mul(g_rot, quat_inv(self.g_tpose))  # (J, 4)
        n_loc = np.empty_like(n_glob)
        pos = np.empty((len(self.parents), 3))
        for j, p in enumerate(self.parents):
            if p < 0 or j == _HIPS:
                n_loc[j] = n_glob[j]
                pos[j] = hips_position if j == _HIPS else 0.0
            else:
                n_loc[j] = quat_mul(quat_inv(n_glob[p]), n_glob[j])
                pos[j] = quat_apply(self.g_tpose[p], np.asarray(offsets[j], dtype=np.float64))
        return pos[_MAPPED], n_loc[_MAPPED]


def _message(address: str, args: Iterable[Any], float_type: str = "f") -> Any:
    m = OscMessageBuilder(address)
    for a in args:
        if isinstance(a, str):
            m.add_arg(a, "s")
        else:
            m.add_arg(float(a) if float_type == "f" else int(a), float_type)
    return m.build()


def _bundles(messages: list[Any], limit: int) -> list[bytes]:
    """Greedy packing: consecutive messages into bundles of at most ``limit`` bytes each."""
    out: list[bytes] = []
    size, current = 0, []
    for m in messages:
        item = 4 + m.size  # a bundle element: int32 size + message
        if current and size + item > limit:
            out.append(_build(current))
            size, current = 0, []
        current.append(m)
        size += item
        if 16 + size > limit:
            raise ValueError(f"VMC: one message of {m.size} bytes exceeds the datagram limit {limit}")
    if current:
        out.append(_build(current))
    return out


def _build(messages: list[Any]) -> bytes:
    b = OscBundleBuilder(IMMEDIATELY)
    for m in messages:
        b.add_content(m)
    return b.build().dgram


class VmcEncoder:
    """One pose -> datagrams (bytes), each under ``limit`` bytes."""

    def __init__(self, *, limit: int = MAX_DATAGRAM, ok_type: str = "f") -> None:
        if ok_type not in ("f", "i"):
            raise ValueError(f"VMC: ok_type must be 'f' or 'i', got {ok_type!r}")
        if limit < 200:
            raise ValueError(f"VMC: datagram limit {limit} is too small for one bone message")
        self.limit = limit
        self.ok_type = ok_type
        self.retarget = Retarget.bandai()

    def bones(self, pose: PoseFrame) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Unity-space local (position (3,), rotation (4,)) of every mapped bone, by Unity name."""
        positions = np.asarray(pose.positions, dtype=np.float64)
        if positions.shape != (len(BANDAI_JOINTS), 3):
            raise ValueError(f"VMC: pose has positions {positions.shape}, expected ({len(BANDAI_JOINTS)}, 3)")
        # VMC's root is the world origin and Hips carries the world position: model.pose's "origin" form
        hips = pose.l_translations(root="origin")[_HIPS]
        pos, rot = self.retarget.apply(pose.rotations, pose.offsets, hips)
        pos, rot = to_unity(pos, rot)
        return {name: (pos[i], rot[i]) for i, name in enumerate(BONE_MAP.values())}

    def encode(self, pose: PoseFrame, t: float) -> list[bytes]:
        messages = [
            _message("/VMC/Ext/Root/Pos", ["root", 0, 0, 0, 0, 0, 0, 1]),
            _message("/VMC/Ext/T", [t]),
            _message("/VMC/Ext/OK", [1], self.ok_type),
        ]
        for name, (p, q) in self.bones(pose).items():
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
                continue  # never send NaN: receivers would corrupt the avatar
            messages.append(_message("/VMC/Ext/Bone/Pos", [name, *p, *q]))
        return _bundles(messages, self.limit)


class VmcSender:
    """A hub subscriber that streams poses to one VMC receiver from its own thread.

    ``sensor=None`` follows every sensor, but an avatar can only follow one: it locks on the first
    sensor that has a pose and moves to another only after ``switch_after`` seconds of silence.
    """

    def __init__(self, host: str, port: int = DEFAULT_PORT, *, sensor: str | None = None,
                 ok_type: str = "f", limit: int = MAX_DATAGRAM, switch_after: float = 1.0, person: int = 0) -> None:
        if not (1 <= int(port) <= 65535):
            raise ValueError(f"VMC: port must be 1..65535, got {port!r}")
        if isinstance(person, bool) or not isinstance(person, int) or person < 0:
            raise ValueError(f"VMC: person must be an index >= 0 (0: the first person), got {person!r}")
        self.person = person  # which of the frame's people (by id) this destination gets
        self.host, self.port, self.sensor = host, int(port), sensor
        self.encoder = VmcEncoder(limit=limit, ok_type=ok_type)
        self.switch_after = switch_after
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._mailbox: DropQueue[tuple[FrameResult, PoseFrame]] = DropQueue(1)
        self._following: str | None = sensor
        self._last_seen = 0.0
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name=f"vmc->{host}:{port}", daemon=True)
        self._handle: Subscription | None = None
        self._hub: Hub | None = None
        self._display: DisplayStreams | None = None
        self._display_key: int | None = None
        self.sent_frames = 0
        self.sent_datagrams = 0
        self.errors = 0  # sendto failures (receiver gone, network down): counted, never raised

    @property
    def dropped(self) -> int:
        """Poses replaced in the mailbox before the sender thread took them."""
        return self._mailbox.dropped

    # --- hub side (pipeline thread) -------------------------------------------------------------

    def _pose_of(self, result: FrameResult) -> PoseFrame | None:
        if self.person == 0 or not result.people:
            return result.pose if self.person == 0 else None
        posed = [p.pose for p in result.people if p.pose is not None]
        return posed[self.person] if self.person < len(posed) else None

    def offer(self, result: FrameResult) -> None:
        pose = self._pose_of(result)
        if pose is None or self._mailbox.closed:
            return
        now = time.perf_counter()
        if self.sensor is None and result.sensor != self._following:
            if self._following is not None and now - self._last_seen < self.switch_after:
                return
            self._following = result.sensor
        self._last_seen = now
        self._mailbox.put((result, pose))

    # --- life cycle ------------------------------------------------------------------------------

    def start(self, hub: Hub | None = None, display: DisplayStreams | None = None) -> VmcSender:
        """Start the sender thread; with ``hub``, also subscribe to it (with ``display``, to the
        display-rate streams of ``server.display`` instead: 60 frames a second)."""
        self._thread.start()
        if display is not None:
            self._display = display
            self._display_key = display.subscribe(self.sensor, self)
        elif hub is not None:
            self._hub = hub
            self._handle = hub.subscribe(self.sensor, self)
        log.info("vmc: sending %s to %s:%d", self.sensor or "the first sensor with a pose", self.host, self.port)
        return self

    def close(self) -> None:
        if self._hub is not None and self._handle is not None:
            self._hub.unsubscribe(self._handle)
            self._handle = None
        if self._display is not None and self._display_key is not None:
            self._display.unsubscribe(self._display_key)
            self._display_key = None
        self._mailbox.close()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close()

    def _run(self) -> None:
        while True:
            item = self._mailbox.get()
            if item is None or self._mailbox.closed:  # closed: what is left is not sent
                return
            result, pose = item
            try:
                datagrams = self.encoder.encode(pose, time.perf_counter() - self._t0)
            except Exception:  # noqa: BLE001 - a bad pose must not kill the sender
                self.errors += 1
                log.exception("vmc: could not encode %s seq %d", result.sensor, result.seq)
                continue
            for d in datagrams:
                try:
                    self._sock.sendto(d, (self.host, self.port))
                    self.sent_datagrams += 1
                except OSError as e:
                    self.errors += 1
                    if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                        log.warning("vmc: sendto %s:%d failed (%s); %d failures", self.host, self.port, e,
                                    self.errors)
            self.sent_frames += 1


def start_vmc(hub: Hub, target: str, *, sensor: str | None = None, ok_type: str = "f",
              display: DisplayStreams | None = None, person: int = 0) -> VmcSender:
    """``movin serve --vmc HOST:PORT``: a started sender subscribed to ``hub`` (or, ``--vmc-rate
    60``, to the display-rate streams), for the frame's ``person``-th person (0: the first)."""
    from server.settings import parse_host_port

    host, port = parse_host_port(target, default_port=DEFAULT_PORT)
    return VmcSender(host, port, sensor=sensor, ok_type=ok_type, person=person).start(hub, display)


def install(app: Any, hub: Hub, settings: Any) -> VmcSender | _Senders | None:
    """App hook: when ``settings.vmc`` is set, start a sender; it is kept as ``app.state.vmc``."""
    target = getattr(settings, "vmc", None)
    if not target:
        return None
    display = None
    if getattr(settings, "vmc_rate", 20) == 60:
        display = getattr(getattr(app.state, "movin", None), "display", None)
        if display is None:
            raise RuntimeError("vmc_rate 60 needs the server's display-rate streams (server.display)")
    targets = [t.strip() for t in target.split(",") if t.strip()]
    if display is not None and len(targets) > 1:
        raise RuntimeError("vmc_rate 60 streams the first person only: give one VMC destination")
    senders = [start_vmc(hub, t, display=display, person=i) for i, t in enumerate(targets)]
    app.state.vmc = senders[0]
    app.state.vmc_people = senders  # one a person, in the order of the destinations
    if len(senders) == 1:
        return senders[0]
    return _Senders(senders)


class _Senders(list):
    """Every person's sender, closed together at shutdown."""

    def close(self) -> None:
        for sender in self:
            sender.close()
