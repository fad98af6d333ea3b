"""The data disk: how much room is left, said the same way everywhere (health, recordings, errors)."""

from __future__ import annotations

import shutil
from pathlib import Path


def free_bytes(path: str | Path) -> int:
    """Free bytes (for this user) on the filesystem of ``path``, or of its nearest existing parent."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def human_bytes(n: float) -> str:
    """``12.3 MiB``: a size for a message."""
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "TiB":
            break
        n /= 1024
    else:
        unit = "TiB"
    return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
