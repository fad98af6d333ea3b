"""``pcd:FOLDER[#HZ]``: one ``.pcd`` or ``.ply`` file a frame, read by Open3D.

Files play in natural order of their names (``frame_2`` before ``frame_10``). Timestamps, in the
first way that applies:

1. a sidecar ``timestamps.txt`` (or ``.csv``) in the folder: one line a frame, either
   ``SECONDS`` (in file order) or ``FILENAME SECONDS`` (space or comma between; ``#`` comments);
2. file names that are decimal numbers of seconds, as ``pcl_ros``'s ``bag_to_pcd`` writes them
   (``1700000000.050000000.pcd``; plain frame numbers such as ``0001.pcd`` only give the order);
3. the frame rate: frame i at i / HZ (``#HZ`` after the folder, default 20).

Points are taken as they are in the file (the sensor frame: x forward, y left, z up). A file that
Open3D cannot read (or that reads as empty while its header declares points) is counted in
``stats.malformed`` and skipped.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats, skip_malformed

SUFFIXES = (".pcd", ".ply")
SIDECARS = ("timestamps.txt", "timestamps.csv")
DEFAULT_RATE_HZ = 20.0
_SECONDS = re.compile(r"\d+\.\d+")
_DECLARED = re.compile(rb"^(?:POINTS|element vertex)\s+(\d+)\s*$", re.MULTILINE)


def natural_key(path: Path) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def read_sidecar(path: Path, files: list[Path]) -> np.ndarray:
    """Timestamps (F,) float64 of ``files`` from a sidecar; ValueError naming the line that is wrong."""
    by_name: dict[str, float] = {}
    plain: list[float] = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\s]+", line) if p]
        try:
            if len(parts) == 1:
                plain.append(float(parts[0]))
            elif len(parts) == 2:
                by_name[Path(parts[0]).name] = float(parts[1])
            else:
                raise ValueError
        except ValueError:
            if number == 1 and len(parts) == 2 and not by_name:  # a CSV header such as "file,timestamp"
                continue
            raise ValueError(f"{path}:{number}: expected SECONDS or FILENAME SECONDS, got {line!r}") from None
    if plain and by_name:
        raise ValueError(f"{path}: mixes SECONDS lines and FILENAME SECONDS lines")
    if by_name:
        missing = [f.name for f in files if f.name not in by_name]
        if missing:
            raise ValueError(f"{path}: no timestamp for {missing[:3]}{' ...' if len(missing) > 3 else ''}")
        return np.array([by_name[f.name] for f in files], dtype=np.float64)
    if len(plain) != len(files):
        raise ValueError(f"{path}: {len(plain)} timestamps for {len(files)} files")
    return np.array(plain, dtype=np.float64)


def stamps_from_names(files: list[Path]) -> np.ndarray | None:
    """Seconds from names such as ``1700000000.050000000.pcd`` (a decimal point in every one: plain
    frame numbers such as ``0001.pcd`` are an order, not a time)."""
    if not all(_SECONDS.fullmatch(f.stem) for f in files):
        return None
    return np.array([float(f.stem) for f in files], dtype=np.float64)


class FolderSource:
    live = False

    def __init__(self, folder: str | Path, name: str | None = None, rate_hz: float | None = None) -> None:
        self.folder = Path(folder)
        self.name = name or f"pcd:{folder}"
        if not self.folder.is_dir():
            raise SourceError(f"{self.name}: no such folder {str(folder)!r}")
        self.files = sorted((p for p in self.folder.iterdir() if p.suffix.lower() in SUFFIXES), key=natural_key)
        if not self.files:
            raise SourceError(f"{self.name}: no .pcd or .ply files in {str(folder)!r}")
        sidecar = next((self.folder / s for s in SIDECARS if (self.folder / s).is_file()), None)
        if sidecar is not None:
            try:
                self.timestamps = read_sidecar(sidecar, self.files)
            except ValueError as e:
                raise SourceError(f"{self.name}: {e}") from None
            self.timing = sidecar.name
        elif rate_hz is None and (named := stamps_from_names(self.files)) is not None:
            self.timestamps, self.timing = named, "file names"
        else:
            rate = DEFAULT_RATE_HZ if rate_hz is None else rate_hz
            self.timestamps = np.arange(len(self.files), dtype=np.float64) / rate
            self.timing = f"{rate:g} Hz"
        gaps = np.diff(self.timestamps)
        self.rate_hz = float(rate_hz or (round(1.0 / np.median(gaps), 3) if len(gaps) and np.median(gaps) > 0
                                         else DEFAULT_RATE_HZ))
        self.n_frames = len(self.files)
        self.stats = SourceStats()

    def frames(self) -> Iterator[SensorFrame]:
        import open3d as o3d

        for path, timestamp in zip(self.files, self.timestamps):
            self.stats.packets += 1
            try:
                cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
                points = np.asarray(cloud.points, dtype=np.float32)  # (N, 3)
                if len(points) == 0 and declared_points(path) != 0:
                    raise ValueError("Open3D read no points from it")
            except Exception as e:  # noqa: BLE001 - one unreadable file is skipped, not the take
                skip_malformed(self.stats, f"{path.name}: {e}")
                continue
            self.stats.frames += 1
            yield SensorFrame(points, float(timestamp))

    def close(self) -> None:
        pass


def declared_points(path: Path) -> int | None:
    """The point count a PCD or PLY header declares (None: no header found)."""
    with path.open("rb") as f:
        head = f.read(4096)
    m = _DECLARED.search(head)
    return int(m.group(1)) if m else None


def open(arg: str, name: str) -> FolderSource:  # noqa: A001 - the registry's entry point
    folder, _, rate = arg.partition("#")
    if not folder:
        raise SourceError(f"{name!r}: expected pcd:FOLDER[#HZ]")
    rate_hz = None
    if rate:
        try:
            rate_hz = float(rate)
        except ValueError:
            rate_hz = -1.0
        if not rate_hz > 0:
            raise SourceError(f"{name!r}: the frame rate after # must be a positive number of Hz, got {rate!r}")
    return FolderSource(folder, name, rate_hz)
