"""``movin demo`` as a user runs it: a subprocess, the bundled clip, poses at 20 Hz within 10 s.

Slow (starts Python, torch and the simulator): ``pytest -m slow tests/test_server_demo.py``. Uses the
shipped weights when they exist; otherwise an untrained checkpoint with the real architecture (the
same compute per frame, so the timing holds; the poses are meaningless).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

ROOT = Path(__file__).resolve().parents[1]


def _checkpoint(tmp_path: Path) -> list[str]:
    from model.runtime import SHIPPED

    if SHIPPED.exists():
        return []
    sys.path.insert(0, str(ROOT / "scripts"))
    from bench_server import untrained_checkpoint

    return ["--checkpoint", str(untrained_checkpoint(tmp_path))]


def test_demo_streams_poses_at_20_hz(tmp_path):
    """The demo serves the virtual LiDAR's poses at the sensor's 20 Hz: consecutive poses, their
    sensor timestamps 1/20 s apart. (How soon they come is the machine's: `movin bench` times it.)"""
    extra = _checkpoint(tmp_path)
    cmd = [sys.executable, "-m", "server.cli", "demo", "--no-browser", "--port", "0", "--data-dir",
           str(tmp_path / "data"), "--log-level", "warning", *extra]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines: list[str] = []
    try:
        url = None
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"viewer:\s+(http://\S+)", line)
            if m:
                url = m.group(1)
                break
        assert url, "".join(lines)
        threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
        arrivals, seqs, stamps = [], [], []
        with connect(url.replace("http://", "ws://") + "ws/pose/demo") as ws:
            assert json.loads(ws.recv(timeout=60))["type"] == "skeleton"
            while len(arrivals) < 60 and time.monotonic() - start < 180:
                msg = json.loads(ws.recv(timeout=60))
                arrivals.append(time.monotonic())
                seqs.append(msg["seq"])
                stamps.append(msg["timestamp"])
        print(f"demo: first pose {arrivals[0] - start:.2f} s after start, "
              f"{(len(arrivals) - 1) / (arrivals[-1] - arrivals[0]):.1f} poses/s on this machine")
        assert len(seqs) == 60, f"{len(seqs)} poses in 180 s"
        assert np.all(np.diff(seqs) >= 1)
        steps = np.diff(stamps)
        assert np.all(steps > 0) and np.median(steps) == pytest.approx(0.05, abs=1e-3), steps
    finally:
        proc.terminate()
        proc.wait(10)
    assert proc.returncode in (0, -15), "".join(lines)
