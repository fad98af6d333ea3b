"""Tests of the Unity client package (unity_client/), with Debian's mcs and mono.

- Runtime/Core + Tests compile and the C# runner passes (it decodes the committed protocol sample).
- Runtime + Editor compile against the UnityEngine stub; the console sample compiles.
- The console sample decodes a Python server's replay of the sample exactly (binary and JSON).
- Slow: the console sample against a real `movin demo`, compared frame by frame with a Python client.
- Package layout: package.json, asmdefs, a .meta with a stable GUID for every file and folder.

Regenerate the .meta files after adding files: ``python tests/test_unity_client.py --write-meta``.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "unity_client"
FIXTURES = REPO / "tests" / "fixtures"
STUB = PACKAGE / "Tests" / "EngineStub~"
MCS = shutil.which("mcs")
MONO = shutil.which("mono")

_skip_without_mono = pytest.mark.skipif(
    MCS is None or MONO is None,
    reason="needs Debian's mono-mcs and mono-runtime (mcs, mono); scripts/setup.sh installs them",
)


def needs_mono(test):
    """Marks a test `mono` and skips it, saying why, where mcs or mono is missing."""
    return pytest.mark.mono(_skip_without_mono(test))


def _cs(folder: Path) -> list[str]:
    return sorted(str(p) for p in folder.glob("*.cs"))


def _mcs(out: Path, sources: list[str], *, target: str = "exe", refs: tuple[Path, ...] = ()) -> None:
    cmd = [MCS, "-langversion:7.2", "-warnaserror+", "-nologo", f"-target:{target}", f"-out:{out}"]
    cmd += [f"-r:{r}" for r in refs] + sources
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"mcs failed for {out.name}:\n{proc.stdout}\n{proc.stderr}"


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    """Compiles everything once per module into a temp dir."""
    if MCS is None or MONO is None:
        pytest.skip("needs mcs and mono")
    out = tmp_path_factory.mktemp("unity_build")
    core = _cs(PACKAGE / "Runtime" / "Core")
    _mcs(out / "MovinTests.exe", core + _cs(PACKAGE / "Tests"))
    _mcs(out / "movin-console.exe", core + _cs(PACKAGE / "Samples~" / "Console"))
    _mcs(out / "movin-latency.exe", core + _cs(PACKAGE / "Samples~" / "Latency"))
    return out


def _last_line_counts(text: str) -> tuple[int, int]:
    last = text.strip().splitlines()[-1]
    m = re.fullmatch(r"(\d+) passed, (\d+) failed", last)
    assert m, f"runner's last line is not 'N passed, N failed': {last!r}"
    return int(m.group(1)), int(m.group(2))


@needs_mono
def test_core_runner_passes(build):
    proc = subprocess.run(
        [MONO, str(build / "MovinTests.exe"), str(FIXTURES)], capture_output=True, text=True, timeout=120
    )
    passed, failed = _last_line_counts(proc.stdout)
    assert failed == 0 and passed > 0, proc.stdout
    assert proc.returncode == 0
    for name in (
        "BinarySampleDecodesToTheJsonValues",
        "JsonSampleDecodesToTheSameValues",
        "UnityConversionCommutesWithRotation",
        "TimestampsPrintAsTheSameDouble",
    ):
        assert f"PASS ProtocolTests.{name}" in proc.stdout or f"PASS MathTests.{name}" in proc.stdout
    for name in ("TwoPersonBinaryStreamDrivesTwoAvatars", "TwoPersonJsonStreamDrivesTwoAvatars"):
        assert f"PASS PeopleTests.{name}" in proc.stdout  # two avatars from the recorded two-person stream


@needs_mono
def test_core_runner_fails_on_a_changed_sample(build, tmp_path):
    """The runner is not a rubber stamp: one flipped float in the sample bytes fails it."""
    data = bytearray((FIXTURES / "pose_sample.bin").read_bytes())
    skeleton_len = 12 + int.from_bytes(data[8:12], "little")
    root_x = skeleton_len + 12 + 16  # first pose's root_position.x
    data[root_x + 3] ^= 0x01
    (tmp_path / "pose_sample.bin").write_bytes(bytes(data))
    for name in ("pose_sample.json", "skeleton_sample.json"):
        shutil.copy(FIXTURES / name, tmp_path / name)
    proc = subprocess.run(
        [MONO, str(build / "MovinTests.exe"), str(tmp_path), "ProtocolTests.BinarySample"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    passed, failed = _last_line_counts(proc.stdout)
    assert failed >= 1 and "binary pose 1 root 0" in proc.stdout and proc.returncode == 1


@needs_mono
def test_runtime_and_editor_compile_against_the_stub(tmp_path):
    """Type-checks the MonoBehaviours and the inspector; see the README for what this does not prove."""
    stub = tmp_path / "UnityEngine.dll"
    _mcs(stub, _cs(STUB), target="library")
    core = tmp_path / "Movin.Client.Core.dll"
    _mcs(core, _cs(PACKAGE / "Runtime" / "Core"), target="library")
    runtime = tmp_path / "Movin.Client.dll"
    _mcs(runtime, _cs(PACKAGE / "Runtime"), target="library", refs=(stub, core))
    _mcs(tmp_path / "Movin.Client.Editor.dll", _cs(PACKAGE / "Editor"), target="library", refs=(stub, core, runtime))


def test_core_has_no_engine_references():
    for path in (PACKAGE / "Runtime" / "Core").glob("*.cs"):
        text = re.sub(r"//.*", "", path.read_text())  # comments may say "no UnityEngine"
        assert not re.search(r"^\s*using\s+Unity", text, re.M), f"{path.name} uses a Unity namespace"
        assert "UnityEngine." not in text, f"{path.name} names UnityEngine"
    asmdef = json.loads((PACKAGE / "Runtime" / "Core" / "Movin.Client.Core.asmdef").read_text())
    assert asmdef["noEngineReferences"] is True and asmdef["references"] == []


def test_the_conversion_lives_in_one_place():
    """Axis flips appear only in MovinCoordinates (DESIGN: one function of the C# client)."""
    flip = re.compile(
        r"new\s+(Vec3|Vector3)\(\s*-\s*(\w+)\.x\s*,\s*\2\.y"  # (-v.x, v.y, ...)
        r"|new\s+(Quat|Quaternion)\(\s*(\w+)\.x\s*,\s*-\s*\4\.y\s*,\s*-\s*\4\.z\s*,\s*\4\.w"  # (q.x, -q.y, -q.z, q.w)
    )
    hits = [p.name for p in PACKAGE.rglob("*.cs") if "EngineStub~" not in str(p) and flip.search(p.read_text())]
    assert hits == ["MovinCoordinates.cs"]


# ---------------------------------------------------------------------------------------------
# Package layout and .meta files

IMPORTERS = {
    ".cs": "MonoImporter:\n  externalObjects: {}\n  serializedVersion: 2\n  defaultReferences: []\n"
    "  executionOrder: 0\n  icon: {instanceID: 0}\n  userData: \n  assetBundleName: \n  assetBundleVariant: \n",
    ".asmdef": "AssemblyDefinitionImporter:\n  externalObjects: {}\n  userData: \n  assetBundleName: \n"
    "  assetBundleVariant: \n",
    ".md": "TextScriptImporter:\n  externalObjects: {}\n  userData: \n  assetBundleName: \n  assetBundleVariant: \n",
    "package.json": "PackageManifestImporter:\n  externalObjects: {}\n  userData: \n  assetBundleName: \n"
    "  assetBundleVariant: \n",
    "default": "DefaultImporter:\n  externalObjects: {}\n  userData: \n  assetBundleName: \n  assetBundleVariant: \n",
}


def _meta_targets() -> list[Path]:
    """Every file and folder Unity imports: not .meta files, not build output, not inside
    EngineStub~ (never imported), not a '~' or '.' folder itself (Unity skips those)."""
    targets = []
    for path in sorted(PACKAGE.rglob("*")):
        rel = path.relative_to(PACKAGE)
        if path.suffix == ".meta" or "EngineStub~" in rel.parts or "bin" in rel.parts or "obj" in rel.parts:
            continue
        if path.is_dir() and (path.name.endswith("~") or path.name.startswith(".")):
            continue
        if any(part.startswith(".") for part in rel.parts):
            continue
        targets.append(path)
    return targets


def _guid(path: Path) -> str:
    return hashlib.md5(f"org.movin.client/{path.relative_to(PACKAGE).as_posix()}".encode()).hexdigest()


def _meta_text(path: Path) -> str:
    head = f"fileFormatVersion: 2\nguid: {_guid(path)}\n"
    if path.is_dir():
        return head + "folderAsset: yes\n" + IMPORTERS["default"]
    if path.name == "package.json":
        return head + IMPORTERS["package.json"]
    return head + IMPORTERS.get(path.suffix, IMPORTERS["default"])


def write_meta() -> None:
    for path in _meta_targets():
        meta = path.with_name(path.name + ".meta")
        if not meta.exists():
            meta.write_text(_meta_text(path))


def test_every_file_and_folder_has_a_stable_meta():
    targets = _meta_targets()
    assert len(targets) > 20
    for path in targets:
        meta = path.with_name(path.name + ".meta")
        assert meta.exists(), f"{path.relative_to(REPO)} has no .meta (python tests/test_unity_client.py --write-meta)"
        text = meta.read_text()
        assert text.startswith("fileFormatVersion: 2\nguid: "), meta
        assert f"guid: {_guid(path)}\n" in text, f"{meta.name}: GUID is not md5 of its path"
        assert ("folderAsset: yes" in text) == path.is_dir(), meta
    metas = [m for m in PACKAGE.rglob("*.meta") if "EngineStub~" not in str(m)]
    orphans = [m for m in metas if not m.with_name(m.name[: -len(".meta")]).exists()]
    assert orphans == [], f"orphan .meta files: {orphans}"
    guids = [re.search(r"guid: (\w+)", m.read_text()).group(1) for m in metas]
    assert len(guids) == len(set(guids)), "duplicate GUIDs"


def test_package_manifest_and_assemblies():
    manifest = json.loads((PACKAGE / "package.json").read_text())
    assert re.fullmatch(r"[a-z0-9-]+(\.[a-z0-9-]+){2,}", manifest["name"]), manifest["name"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", manifest["version"]) and manifest["license"] == "Apache-2.0"
    assert re.fullmatch(r"\d{4}\.\d", manifest["unity"])
    assert {s["path"] for s in manifest["samples"]} == {"Samples~/SceneSetup", "Samples~/Console", "Samples~/Latency"}
    for sample in manifest["samples"]:
        assert (PACKAGE / sample["path"] / "README.md").exists()
    for name in ("README.md", "CHANGELOG.md", "LICENSE"):
        assert (PACKAGE / name).stat().st_size > 200, name
    assert "Apache License" in (PACKAGE / "LICENSE").read_text()
    asmdefs = {json.loads(p.read_text())["name"]: json.loads(p.read_text()) for p in PACKAGE.rglob("*.asmdef")}
    assert set(asmdefs) == {
        "Movin.Client.Core",
        "Movin.Client",
        "Movin.Client.Editor",
        "Movin.Client.Tests",
        "Movin.Client.Samples.Console",
        "Movin.Client.Samples.Latency",
    }
    assert asmdefs["Movin.Client"]["references"] == ["Movin.Client.Core"]
    assert asmdefs["Movin.Client.Editor"]["includePlatforms"] == ["Editor"]
    assert asmdefs["Movin.Client.Tests"]["defineConstraints"] == ["MOVIN_CLIENT_TESTS"]
    readme = (PACKAGE / "README.md").read_text()
    assert "does **not** prove" in readme


# ---------------------------------------------------------------------------------------------
# The console sample against live servers

FRAME = re.compile(
    r"frame seq=(?P<seq>\d+) t=(?P<t>\S+) root=(?P<root>\S+) rot0=(?P<rot0>\S+) contacts=(?P<contacts>\S+) "
    r"rotsum=(?P<rotsum>\S+) latency_ms=(?P<latency>\S+) unity_root=(?P<unity_root>\S+)"
)


def _f32(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split(",")], dtype=np.float32)


def _check_frame_line(match: re.Match, message: dict) -> None:
    """The console's printed values equal the message's float32 values exactly."""
    assert int(match["seq"]) == message["seq"]
    assert float(match["t"]) == message["timestamp"]
    root = np.float32(message["root_position"])
    np.testing.assert_array_equal(_f32(match["root"]), root)
    np.testing.assert_array_equal(_f32(match["rot0"]), np.float32(message["rotations"][0]))
    np.testing.assert_array_equal(_f32(match["contacts"]), np.float32(message["contacts"]))
    rotsum = 0.0
    for q in message["rotations"]:
        for c in q:
            rotsum += float(np.float32(c))
    assert float(match["rotsum"]) == rotsum
    np.testing.assert_array_equal(_f32(match["unity_root"]), root * np.float32([-1, 1, 1]))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _ReplayServer:
    """A websockets server on an ephemeral port that sends the committed sample to each client."""

    def __init__(self, messages: list[dict], *, close_after_sending: bool = False):
        self.messages = messages
        self.close_after_sending = close_after_sending
        self.connections = 0
        self.port = 0
        self._ready = threading.Event()
        self._stop: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _handler(self, ws):
        from formats.protocol import encode_binary, encode_json

        self.connections += 1
        binary = "format=binary" in ws.request.path
        for m in self.messages:
            await ws.send(encode_binary(m) if binary else encode_json(m))
            await asyncio.sleep(0.005)
        if self.close_after_sending:
            await ws.close()
        else:
            await ws.wait_closed()

    async def _main(self):
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self._handler, "127.0.0.1", 0) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(10), "replay server did not start"
        return self

    def __exit__(self, *exc):
        self._loop.call_soon_threadsafe(self._stop.set_result, None)
        self._thread.join(10)


@needs_mono
@pytest.mark.parametrize("fmt", ["binary", "json"])
def test_console_decodes_a_replayed_sample_exactly(build, fmt):
    pytest.importorskip("websockets")
    sys.path.insert(0, str(REPO))
    messages = json.loads((FIXTURES / "pose_sample.json").read_text())
    with _ReplayServer(messages) as server:
        url = f"ws://127.0.0.1:{server.port}/ws/pose/replay?format={fmt}"
        proc = subprocess.run(
            [MONO, str(build / "movin-console.exe"), url, "--frames", "4", "--timeout", "20"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "skeleton joints=22 fps=20 root=joint_Root"
    frames = [FRAME.fullmatch(line) for line in lines[1:]]
    assert len(frames) == 4 and all(frames), lines
    for match, message in zip(frames, messages[1:], strict=True):
        _check_frame_line(match, message)


@needs_mono
def test_console_reconnects_after_the_server_closes(build):
    """The client reconnects with backoff; each connection starts with a skeleton again."""
    pytest.importorskip("websockets")
    sys.path.insert(0, str(REPO))
    messages = json.loads((FIXTURES / "pose_sample.json").read_text())
    with _ReplayServer(messages, close_after_sending=True) as server:
        url = f"ws://127.0.0.1:{server.port}/ws/pose/replay?format=binary"
        proc = subprocess.run(
            [MONO, str(build / "movin-console.exe"), url, "--frames", "8", "--timeout", "20"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        connections = server.connections
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    frames = [FRAME.fullmatch(line) for line in lines if line.startswith("frame ")]
    assert [int(m["seq"]) for m in frames] == [0, 1, 2, 2**32 - 1] * 2
    assert connections >= 2 and "server closed the connection" in proc.stderr


def _server_importable() -> bool:
    try:
        import server.main  # noqa: F401
    except Exception:
        return False
    return True


@needs_mono
@pytest.mark.slow
def test_console_matches_a_python_client_on_movin_demo(build, tmp_path):
    """The console sample and a Python client on the same `movin demo` stream see the same values.

    ``MOVIN_DEMO_CHECKPOINT=path`` runs the demo with that checkpoint instead of the shipped one.
    """
    if not _server_importable():
        pytest.skip("server.main is not importable yet: `movin demo` is not available")
    from websockets.sync.client import connect

    from formats.protocol import decode_message

    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log_path = tmp_path / "movin-demo.log"
    log = log_path.open("w")  # a file, not a pipe: a full pipe would stall the server
    extra = ["--checkpoint", os.environ["MOVIN_DEMO_CHECKPOINT"]] if os.environ.get("MOVIN_DEMO_CHECKPOINT") else []
    server = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "demo", "--no-browser", "--port", str(port), *extra],
        cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip

    def url_of(fmt: str) -> str:
        return f"ws://127.0.0.1:{port}/ws/pose/demo?format={fmt}"

    url = url_of("binary")
    received: dict[int, dict] = {}
    stop = threading.Event()
    errors: list[BaseException] = []

    def python_client():
        try:
            with connect(url, open_timeout=10, max_size=2**22) as ws:
                while not stop.is_set():
                    try:
                        message = decode_message(ws.recv(timeout=1.0))
                    except TimeoutError:
                        continue
                    if message["type"] == "pose":
                        received[message["seq"]] = message
        except BaseException as e:  # reported by the test below
            errors.append(e)

    try:
        deadline = time.monotonic() + 90
        while True:  # wait until the stream answers
            assert server.poll() is None, f"movin demo exited:\n{log_path.read_text()[-3000:]}"
            assert time.monotonic() < deadline, "movin demo did not serve the pose stream within 90 s"
            try:
                with connect(url, open_timeout=2) as ws:
                    if decode_message(ws.recv(timeout=5))["type"] == "skeleton":
                        break
            except Exception:
                time.sleep(0.5)
        client = threading.Thread(target=python_client, daemon=True)
        client.start()
        time.sleep(0.5)
        # Two console clients at once: one on the binary stream, one on the JSON stream.
        consoles = {
            fmt: subprocess.Popen(
                [MONO, str(build / "movin-console.exe"), url_of(fmt), "--frames", "120", "--timeout", "60"],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for fmt in ("binary", "json")
        }
        outputs = {fmt: proc.communicate(timeout=120) for fmt, proc in consoles.items()}
        time.sleep(0.3)
        stop.set()
        client.join(5)
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
    assert not errors, errors
    for fmt, (stdout, stderr) in outputs.items():
        assert consoles[fmt].returncode == 0, f"{fmt}: {stdout[-2000:]}{stderr[-2000:]}"
        frames = [m for m in (FRAME.fullmatch(line) for line in stdout.splitlines()) if m]
        assert len(frames) == 120, fmt
        matched = 0
        for match in frames:
            message = received.get(int(match["seq"]))
            if message is not None:
                _check_frame_line(match, message)
                matched += 1
        assert matched >= 100, f"{fmt}: only {matched} of 120 console frames were also seen by the Python client"


if __name__ == "__main__":
    if sys.argv[1:] == ["--write-meta"]:
        write_meta()
        print("wrote missing .meta files under unity_client/")
    else:
        print("usage: python tests/test_unity_client.py --write-meta")
