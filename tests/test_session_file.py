"""formats.session_file: the session file's writer and its one reader, and the errors that name the problem."""

from __future__ import annotations

import numpy as np
import pytest

from formats.session_file import SessionFile, SessionFileError
from model.sensor import SensorSpec


def _arrays(n_frames=4):
    rng = np.random.default_rng(0)
    frames = [rng.normal(size=(3 + k, 3)).astype(np.float32) for k in range(n_frames)]
    return {
        "points": np.concatenate(frames), "frame_offsets": np.cumsum([0] + [len(f) for f in frames]).astype(np.int64),
        "timestamps": np.arange(n_frames) / 20.0, "empty_frames": np.int64(1),
        "foreground": np.zeros(sum(len(f) for f in frames), bool), "sensor": np.array(SensorSpec().to_json()),
    }, frames


def test_round_trip_and_frames(tmp_path):
    arrays, frames = _arrays()
    path = SessionFile(arrays).save(tmp_path / "s.npz")
    sf = SessionFile.load(path)
    assert sf.n_frames == 4 and sf.empty_frames == 1 and isinstance(sf.sensor, SensorSpec)
    for got, want in zip(sf.frames(), frames, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(sf.timestamps, arrays["timestamps"])
    assert sf.T_world_sensor is None and "sensor" in sf and sf.foreground.dtype == bool


def test_optional_keys_have_defaults():
    arrays, _ = _arrays()
    for key in ("timestamps", "empty_frames", "foreground", "sensor"):
        arrays.pop(key)
    sf = SessionFile(arrays)
    assert sf.empty_frames == 0 and sf.foreground is None and sf.sensor is None
    np.testing.assert_allclose(sf.timestamps, np.arange(4) / 20.0)


@pytest.mark.parametrize(("change", "message"), [
    (lambda a: a.pop("frame_offsets"), r"missing keys \['frame_offsets'\]"),
    (lambda a: a.update(points=a["points"][:, :2]), "'points' is float32"),
    (lambda a: a.update(frame_offsets=a["frame_offsets"][:-1]), "does not index"),
    (lambda a: a.update(frame_offsets=a["frame_offsets"][::-1].copy()), "does not index"),
    (lambda a: a.update(timestamps=np.zeros(3)), "'timestamps' has shape"),
    (lambda a: a.update(foreground=np.zeros(2, bool)), "'foreground' has shape"),
    (lambda a: a.update(empty_frames=np.int64(9)), "'empty_frames' is 9"),
    (lambda a: a.update(sensor=np.array("{not json")), "'sensor' is not a sensor description"),
])
def test_bad_sessions_name_what_is_wrong(change, message):
    arrays, _ = _arrays()
    change(arrays)
    with pytest.raises(SessionFileError, match=message):
        SessionFile(arrays)


def test_unreadable_files(tmp_path):
    with pytest.raises(SessionFileError, match="no such file"):
        SessionFile.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(SessionFileError, match="cannot read session"):
        SessionFile.load(tmp_path / "junk.npz")
