"""`movin infer` makes the live server session's poses, frame for frame, through person dropouts.

One simulated session (the bundled demo clip, 10 empty-room frames) with the person cut out of two
stretches of frames: two frames (the tracker coasts through them) and six (the third miss loses the
person, the tracker resets, and finds them afresh). `movin infer` runs on the file (its JSON
output); the live server's session (``server.app.Server.open_session``: the shipped model, the
settings' smoothing and lost_after, the worker thread) gets the same frames one at a time, with
the calibration `infer` derives. Every frame must agree: a pose on both or on neither, and the
same pose to float tolerance.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from evaluation.infer import cmd_infer, load_source, source_calibration
from formats.session_file import SessionFile

EMPTY = 10
CUT = (range(12, 14), range(24, 30))  # clip frames with the person cut out


@pytest.fixture(scope="module")
def dropout_session(tmp_path_factory):
    from model.bvh import read_bvh
    from sim.assets import demo_clip_path
    from sim.session import simulate_session

    clip = read_bvh(demo_clip_path(), fps=20).slice(0, 40)
    sf = SessionFile(simulate_session(clip, seed=11, empty_frames=EMPTY, body="original"))
    cut = {EMPTY + k for r in CUT for k in r}
    frames, masks = [], []
    for i in range(sf.n_frames):
        points, fg = sf.frame(i), sf.foreground[sf.frame_slice(i)]
        keep = ~fg if i in cut else np.ones(len(fg), bool)
        frames.append(points[keep])
        masks.append(fg[keep])
    arrays = dict(sf.arrays)
    arrays["points"] = np.concatenate(frames).astype(np.float32)
    arrays["foreground"] = np.concatenate(masks)
    arrays["frame_offsets"] = np.concatenate([[0], np.cumsum([len(f) for f in frames])]).astype(np.int64)
    arrays.pop("beam_index")
    path = SessionFile(arrays).save(tmp_path_factory.mktemp("infer") / "dropouts.npz")
    return path


def _live_results(path, tmp_path):
    from server.app import Server
    from server.settings import Settings

    src = load_source(path)
    calibration = source_calibration(src, None)  # what `movin infer` calibrates with
    server = Server(Settings(data_dir=tmp_path, port=0))
    server.prepare()
    session = server.open_session("x")
    got, ready = [], threading.Event()

    class Collect:
        def offer(self, result):
            got.append(result)
            ready.set()

    server.hub.subscribe("x", Collect())
    try:
        session.set_calibration(calibration)
        for i in range(src.empty_frames, len(src.frames)):  # one at a time: nothing queued, nothing dropped
            ready.clear()
            session.submit(float(src.timestamps[i]), src.frames[i])
            assert ready.wait(30), f"the session did not process frame {i}"
    finally:
        server.close()
    assert session.frames_dropped == 0
    return got


def test_infer_makes_the_live_sessions_poses_frame_for_frame(dropout_session, tmp_path):
    out = tmp_path / "take.json"
    assert cmd_infer([str(dropout_session), "-o", str(tmp_path / "take.bvh"), "--json", str(out)]) == 0
    offline = json.loads(out.read_text())
    live = _live_results(dropout_session, tmp_path / "server")
    assert len(offline) == len(live) == 40
    for k, (o, r) in enumerate(zip(offline, live, strict=True)):
        assert (o is None) == (r.pose is None), f"clip frame {k}: infer {o is not None}, live {r.pose is not None}"
        if o is None:
            continue
        assert o["timestamp"] == r.timestamp
        for key in ("root_position", "rotations", "offsets", "contacts", "positions"):
            np.testing.assert_allclose(np.array(o[key]), getattr(r.pose, key), rtol=0, atol=1e-9,
                                       err_msg=f"clip frame {k}: {key}")
    # the dropouts did what they are there for: coasting through the short one, a loss in the long one
    first, second = CUT
    assert all(not live[k].found for k in first) and all(live[k].pose is not None for k in first)
    states = [live[k].state for k in second]
    assert "lost" in states and live[second[0] + 2].pose is not None and live[second[0] + 3].pose is None
    assert live[second[-1] + 1].state == "tracking" and live[second[-1] + 1].pose is not None
