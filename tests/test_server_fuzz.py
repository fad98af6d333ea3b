"""REST fuzzing with schemathesis (its CLI, ``st run``) against the served OpenAPI document.

Slow (a few hundred generated requests): ``pytest -m slow tests/test_server_fuzz.py``. The check is
``not_a_server_error``: whatever the fuzzer sends, the server answers 2xx/4xx, never 5xx. Half the
generated cases are pointed at a live, calibrated sensor (tests/server_fuzz_hooks.py) so the
calibration code paths run, not only the 404 of unknown sensors.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from server_doubles import fake_factory, scene, wait_until

from server.app import create_app
from server.main import ServerThread
from server.settings import Settings

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

TESTS = Path(__file__).parent


def test_rest_fuzz_finds_no_server_error(tmp_path):
    st = shutil.which("st") or str(Path(sys.executable).parent / "st")
    if not Path(st).exists():
        pytest.skip("schemathesis CLI (st) not installed")
    sc = scene()
    app = create_app(Settings(port=0, data_dir=tmp_path, capture_timeout_s=0.5), estimator_factory=fake_factory())
    with ServerThread(app) as srv:
        server = app.state.movin
        session = server.open_session("x")
        for k, f in enumerate(sc.empty[:10], start=1):  # one at a time: none dropped as a burst
            session.submit(time.time(), f)
            assert wait_until(lambda k=k: session.frames_processed >= k)
        session.set_calibration(server.calibrator.fit("x", sc.empty[:5], ground=True, background=True))
        env = dict(os.environ, SCHEMATHESIS_HOOKS="server_fuzz_hooks", MOVIN_FUZZ_SENSOR="x",
                   PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
        cmd = [st, "run", f"{srv.url}/openapi.json", "--checks", "not_a_server_error", "--max-examples", "60",
               "--seed", "1", "--workers", "1", "--no-color", "--max-time", "240",
               "--phases", "examples,coverage,fuzzing,stateful"]
        run = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=800)
        report = run.stdout[-6000:] + run.stderr[-2000:]
        print(report)
        assert run.returncode == 0, report
        assert httpx.get(f"{srv.url}/api/health").json()["status"] == "ok"
