"""VMC output: encoding (Unity space, identity-rest T-pose, float32, datagram size) and a live UDP stream."""

from __future__ import annotations

import struct
import threading
import time

import numpy as np
import pytest
from pythonosc import dispatcher as osc_dispatcher
from pythonosc import osc_server
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from pythonosc.parsing import osc_types
from server_doubles import wait_until

from model.kinematics import forward_kinematics
from model.pose import PoseFrame
from model.rotations import quat_apply, quat_from_axis_angle, quat_mul
from model.skeleton import BANDAI_JOINTS, bandai_skeleton, bandai_tpose_rotations
from server.hub import FrameResult, Hub
from server.vmc import BONE_MAP, MAX_DATAGRAM, VmcEncoder, VmcSender, to_unity


def make_pose(l_rot: np.ndarray, hips: tuple[float, float, float] = (0.3, 0.95, 2.5)) -> PoseFrame:
    sk = bandai_skeleton()
    pose = PoseFrame(np.asarray(hips, dtype=np.float64), l_rot, sk.offsets.copy(), np.array([0.9, 0.1]),
                     np.zeros((22, 3)))
    pos, _ = forward_kinematics(sk.parents, pose.l_translations(root="origin"), l_rot)
    return pose.copy(root_position=pos[1].copy(), positions=pos)  # the pelvis where FK put it (l_rot[0] may turn it)


def random_rotations(rng: np.random.Generator, scale: float = 0.6) -> np.ndarray:
    J = len(BANDAI_JOINTS)
    return quat_mul(quat_from_axis_angle(rng.normal(scale=scale, size=(J, 3))), bandai_tpose_rotations())


def message_items(dgram: bytes) -> list[tuple[str, str, list]]:
    """(address, type tags, args) of every message in one datagram (a bundle or a message)."""
    out = []
    packets = OscBundle(dgram) if OscBundle.dgram_is_bundle(dgram) else None
    contents = [p for p in packets] if packets is not None else [OscMessage(dgram)]
    for m in contents:
        if isinstance(m, OscBundle):
            raise AssertionError("nested bundles are not expected")
        address, i = osc_types.get_string(m.dgram, 0)
        tags, _ = osc_types.get_string(m.dgram, i)
        out.append((address, tags, list(m.params)))
    return out


def test_tpose_streams_identity_rotations():
    enc = VmcEncoder()
    bones = enc.bones(make_pose(bandai_tpose_rotations()))
    assert set(bones) == set(BONE_MAP.values())
    for name, (_, q) in bones.items():
        assert abs(abs(q[3]) - 1.0) < 1e-6, f"{name}: T-pose gives {q}, not identity"  # float32 on the wire


def test_tpose_bone_positions_are_world_aligned():
    """In the identity-rest avatar the T-pose arms lie along the Unity x axis, the legs along -y."""
    bones = VmcEncoder().bones(make_pose(bandai_tpose_rotations()))
    for name, axis, sign in (("LeftLowerArm", 0, -1), ("RightLowerArm", 0, 1), ("LeftLowerLeg", 1, -1)):
        p = bones[name][0]
        assert sign * p[axis] > 0.2 and np.linalg.norm(np.delete(p, axis)) < 0.02, (name, p)
    # the pelvis position goes out unchanged but for the mirrored x
    np.testing.assert_allclose(bones["Hips"][0], [-0.3, 0.95, 2.5])


def test_retarget_fk_reproduces_bandai_fk():
    """FK of the retargeted avatar (converted back from Unity space) lands on the pose's joints."""
    rng = np.random.default_rng(0)
    enc = VmcEncoder()
    pose = make_pose(random_rotations(rng))
    bones = enc.bones(pose)
    names = list(BONE_MAP)  # Bandai names, in the order of the Unity bones
    parent_of = {n: BANDAI_JOINTS[bandai_skeleton().parents[BANDAI_JOINTS.index(n)]] for n in names}
    g_pos: dict[str, np.ndarray] = {}
    g_rot: dict[str, np.ndarray] = {}
    for bandai, unity in BONE_MAP.items():
        p, q = to_unity(*bones[unity])  # the conversion is its own inverse
        parent = parent_of[bandai]
        if parent in g_rot:
            g_pos[bandai] = g_pos[parent] + quat_apply(g_rot[parent], p)
            g_rot[bandai] = quat_mul(g_rot[parent], q)
        else:
            g_pos[bandai], g_rot[bandai] = p, q
    for n in names:
        np.testing.assert_allclose(g_pos[n], pose.positions[BANDAI_JOINTS.index(n)], atol=1e-9, err_msg=n)


def test_unity_conversion_mirrors_handedness():
    p, q = to_unity(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3, 0.9]))
    np.testing.assert_array_equal(p, [-1.0, 2.0, 3.0])
    np.testing.assert_array_equal(q, [0.1, -0.2, -0.3, 0.9])
    # a turn about +y by a (right-handed) is the same physical turn: in Unity it reads as -a about y
    a = 0.7
    _, qu = to_unity(np.zeros(3), quat_from_axis_angle(np.array([0.0, a, 0.0])))
    np.testing.assert_allclose(qu, quat_from_axis_angle(np.array([0.0, -a, 0.0])), atol=1e-12)


def test_encode_float32_and_datagram_limit():
    enc = VmcEncoder()
    datagrams = enc.encode(make_pose(random_rotations(np.random.default_rng(1))), 1.5)
    assert len(datagrams) >= 2, "21 bones do not fit one datagram under 1400 bytes"
    seen = {}
    for d in datagrams:
        assert len(d) < MAX_DATAGRAM <= 1500
        for address, tags, args in message_items(d):
            seen.setdefault(address, []).append(args)
            numeric = tags[2:] if address in ("/VMC/Ext/Bone/Pos", "/VMC/Ext/Root/Pos") else tags[1:]
            assert set(numeric) == {"f"}, f"{address} has type tags {tags}"
    assert len(seen["/VMC/Ext/Bone/Pos"]) == len(BONE_MAP) == 21
    assert seen["/VMC/Ext/OK"] == [[1.0]]
    assert seen["/VMC/Ext/T"][0][0] == pytest.approx(1.5)
    assert seen["/VMC/Ext/Root/Pos"] == [["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]


def test_ok_as_int_option_and_bad_arguments():
    d = VmcEncoder(ok_type="i").encode(make_pose(bandai_tpose_rotations()), 0.0)
    tags = {a: t for dg in d for a, t, _ in message_items(dg)}
    assert tags["/VMC/Ext/OK"] == ",i"
    with pytest.raises(ValueError, match="ok_type"):
        VmcEncoder(ok_type="d")
    with pytest.raises(ValueError, match="port"):
        VmcSender("127.0.0.1", 70000)
    with pytest.raises(ValueError, match="positions"):
        bad = make_pose(bandai_tpose_rotations())
        VmcEncoder().bones(PoseFrame(bad.root_position, bad.rotations, bad.offsets, bad.contacts, bad.positions[:5]))


def test_nan_bones_are_not_sent():
    pose = make_pose(bandai_tpose_rotations())
    rot = pose.rotations.copy()
    rot[BANDAI_JOINTS.index("Hand_L")] = np.nan
    items = [i for d in VmcEncoder().encode(PoseFrame(pose.root_position, rot, pose.offsets, pose.contacts,
                                                 pose.positions), 0.0) for i in message_items(d)]
    names = [args[0] for a, _, args in items if a == "/VMC/Ext/Bone/Pos"]
    assert "LeftHand" not in names and "Head" in names


class RawOscServer(osc_server.ThreadingOSCUDPServer):
    """A python-osc UDP server that also keeps every raw datagram with its arrival time."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.datagrams: list[tuple[float, bytes]] = []

    def verify_request(self, request, client_address):
        self.datagrams.append((time.perf_counter(), request[0]))
        return super().verify_request(request, client_address)


def test_live_stream_to_python_osc_server():
    """Poses through a Hub reach a real python-osc server on loopback: every bone of every pose."""
    received: list[tuple[float, str]] = []
    arrived = threading.Condition()

    def on_bone(addr, name, *vals):
        with arrived:
            received.append((time.perf_counter(), name))
            arrived.notify_all()

    disp = osc_dispatcher.Dispatcher()
    disp.map("/VMC/Ext/Bone/Pos", on_bone)
    server = RawOscServer(("127.0.0.1", 0), disp)
    port = server.server_address[1]
    serve = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    serve.start()

    hub = Hub()
    sender = VmcSender("127.0.0.1", port).start(hub)
    rng = np.random.default_rng(2)
    poses = [make_pose(random_rotations(rng, 0.3)) for _ in range(8)]
    stop = threading.Event()

    def feed():  # the pipeline thread, in lock-step with the receiver: one pose, then its bones
        for seq in range(40):
            n = len(received)
            empty = np.zeros((0, 3), np.float32)
            hub.publish(FrameResult("demo", seq, seq / 20, empty, None, None, poses[seq % 8], {}, "tracking"))
            with arrived:
                arrived.wait_for(lambda n=n: len(received) >= n + len(BONE_MAP) or stop.is_set(), timeout=10)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        feeder.join(60)
    finally:
        stop.set()
        feeder.join(2)
        sender.close()
        server.shutdown()
        server.server_close()

    names = {n for _, n in received}
    assert names == set(BONE_MAP.values()), f"bones missing: {set(BONE_MAP.values()) - names}"
    # counted, not timed: one Hips per pose sent, every pose sent (the sender never had two waiting)
    hips = [t for t, n in received if n == "Hips"]
    assert len(hips) == sender.sent_frames == 40 and sender.dropped == 0
    assert server.datagrams
    for _, d in server.datagrams:
        assert len(d) < 1500
        assert OscBundle.dgram_is_bundle(d)
        for address, tags, _ in message_items(d):
            numeric = tags[2:] if address.endswith("/Pos") else tags[1:]
            assert set(numeric) <= {"f"} and len(numeric) > 0, (address, tags)
    assert sender.errors == 0


def test_offer_never_blocks_while_the_sender_is_stuck():
    """The pipeline thread's offer only swaps the mailbox: with the sender thread stuck in sendto,
    199 more offers return at once and the mailbox keeps the newest (198 replaced, counted)."""

    class StuckSocket:
        def __init__(self):
            self.entered, self.release = threading.Event(), threading.Event()

        def sendto(self, data, address):
            self.entered.set()
            self.release.wait(10)
            return len(data)

        def close(self):
            pass

    sender = VmcSender("127.0.0.1", 9)
    sender._sock.close()
    sender._sock = stuck = StuckSocket()
    sender.start()
    pose = make_pose(bandai_tpose_rotations())
    empty = np.zeros((0, 3), np.float32)
    sender.offer(FrameResult("demo", 0, 0.0, empty, None, None, pose, {}, "tracking"))
    assert stuck.entered.wait(5)
    offers = threading.Thread(target=lambda: [
        sender.offer(FrameResult("demo", i, i / 20, empty, None, None, pose, {}, "tracking")) for i in range(1, 200)])
    offers.start()
    offers.join(10)
    assert not offers.is_alive(), "offer() waited for the stuck sender"
    assert sender.dropped == 198 and sender.sent_frames == 0
    assert sender._mailbox.get(timeout=0)[0].seq == 199  # the newest waits
    stuck.release.set()
    sender.close()


def test_follows_one_sensor_at_a_time():
    sender = VmcSender("127.0.0.1", 9, switch_after=10.0)
    pose = make_pose(bandai_tpose_rotations())
    empty = np.zeros((0, 3), np.float32)
    sender.offer(FrameResult("a", 0, 0.0, empty, None, None, pose, {}, "tracking"))
    sender.offer(FrameResult("b", 0, 0.0, empty, None, None, pose, {}, "tracking"))
    assert sender._mailbox.get(timeout=0)[0].sensor == "a" and sender.dropped == 0
    sender.close()


def test_struct_floats_are_single_precision():
    """The wire value of a bone coordinate is the float32 rounding of the double it came from."""
    d = VmcEncoder().encode(make_pose(bandai_tpose_rotations(), hips=(0.1, 0.9, 2.0)), 0.0)
    hips = [args for dg in d for a, _, args in message_items(dg) if a == "/VMC/Ext/Bone/Pos" and args[0] == "Hips"]
    assert hips[0][2] == struct.unpack(">f", struct.pack(">f", 0.9))[0]


@pytest.mark.slow
def test_server_with_vmc_setting_streams_to_a_receiver(tmp_path):
    """`--vmc HOST:PORT` end to end: the app installs the sender; the virtual LiDAR's poses arrive."""
    from pathlib import Path

    from server.app import create_app
    from server.main import ServerThread
    from server.settings import Settings
    from server.sources import make_source
    from tests.test_recorder import MovingEstimator

    received: list[tuple[float, str]] = []
    disp = osc_dispatcher.Dispatcher()
    disp.map("/VMC/Ext/Bone/Pos", lambda addr, name, *vals: received.append((time.perf_counter(), name)))
    osc = RawOscServer(("127.0.0.1", 0), disp)
    threading.Thread(target=osc.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    clip = Path(__file__).resolve().parents[1] / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"
    settings = Settings(data_dir=tmp_path, port=0, vmc=f"127.0.0.1:{osc.server_address[1]}")
    source = make_source(f"sim:{clip}", "demo", auto_calibrate="always")
    app = create_app(settings, estimator_factory=lambda: (MovingEstimator(), None), sources=[source])
    srv = ServerThread(app, settings).start()
    try:
        assert wait_until(lambda: received, 30), "no VMC bone message within 30 s of the server's start"
        hips_count = lambda: sum(n == "Hips" for _, n in received)
        assert wait_until(lambda: hips_count() >= 40, 60), f"{hips_count()} poses' bones in 60 s"
        sender = app.state.vmc
    finally:
        srv.stop()
        osc.shutdown()
        osc.server_close()
    # counted, not timed: every pose's bones arrive (the rate is the source's, measured, printed)
    names = {n for _, n in received}
    assert len(names) >= 15, sorted(names)
    hips = [t for t, n in received if n == "Hips"]
    rate = (len(hips) - 1) / (hips[-1] - hips[0])
    sizes = [len(d) for _, d in osc.datagrams]
    print(f"VMC from the server: {len(names)} bones, {len(hips)} poses at {rate:.1f} Hz, "
          f"datagrams {min(sizes)}..{max(sizes)} B")
    for _, d in osc.datagrams:
        assert len(d) < 1500
        for address, tags, _ in message_items(d):
            numeric = tags[2:] if address.endswith("/Pos") else tags[1:]
            assert set(numeric) == {"f"}, (address, tags)
    assert sender.sent_frames > 0 and sender.errors == 0


def test_each_person_to_their_own_destination():
    """`--vmc A,B`: the frame's first person (lowest id) to A, the second to B; B gets nothing
    while one person is tracked."""
    from tracker import PersonResult

    received: dict[int, list] = {0: [], 1: []}
    servers, senders = [], []
    for i in (0, 1):
        disp = osc_dispatcher.Dispatcher()
        disp.map("/VMC/Ext/Bone/Pos", lambda addr, name, *vals, i=i: received[i].append(vals[:3])
                 if name == "Hips" else None)
        srv = RawOscServer(("127.0.0.1", 0), disp)
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        servers.append(srv)
        senders.append(VmcSender("127.0.0.1", srv.server_address[1], person=i).start())
    tpose = random_rotations(np.random.default_rng(1), 0.0)
    a, b = make_pose(tpose, hips=(-1.0, 0.9, 3.0)), make_pose(tpose, hips=(1.0, 0.9, 3.0))
    empty = np.zeros((0, 3), np.float32)
    two = FrameResult("demo", 0, 0.0, empty, None, None, a, {}, "tracking",
                      people=(PersonResult(1, "tracking", a), PersonResult(2, "tracking", b)))
    one = FrameResult("demo", 1, 0.05, empty, None, None, b, {}, "tracking", people=(PersonResult(2, "tracking", b),))
    try:
        for s in senders:
            s.offer(two)
        deadline = time.monotonic() + 10
        while (not received[0] or not received[1]) and time.monotonic() < deadline:
            time.sleep(0.01)
        for s in senders:
            s.offer(one)
        deadline = time.monotonic() + 10
        while senders[0].sent_frames < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        for s in senders:
            s.close()
        for srv in servers:
            srv.shutdown()
            srv.server_close()
    # Unity space mirrors x: person 1 at world x = -1 arrives at +1, person 2 at -1
    assert received[0][0][0] == pytest.approx(-a.root_position[0], abs=1e-5)
    assert received[1][0][0] == pytest.approx(-b.root_position[0], abs=1e-5)
    assert a.root_position[0] < 0 < b.root_position[0]
    assert senders[0].sent_frames == 2 and senders[1].sent_frames == 1  # one person: the second gets nothing
    with pytest.raises(ValueError, match="person"):
        VmcSender("127.0.0.1", 9000, person=-1)
