"""Honest splits of the motion data: by clip, by whole style, by whole kind of motion.

Every clip of the shared data is named ``dataset-N_<content>_<style>_<NNN>.bvh`` (the archive's
``data/*.json`` holds the same labels as ids). A clip belongs to exactly one place:

- ``style`` split: every clip of a held-out style, whatever its content. Validation side:
  dataset-1 ``childish`` and dataset-2 ``youthful``; test side: dataset-1 ``giant`` and
  ``chimpira`` and dataset-2 ``exhausted``.
- ``content`` split: every clip of a held-out kind of motion (the rare, distinct kinds of
  dataset-1), whatever its style. Validation side: ``punch``, ``call``, ``respond``; test side:
  ``dance-short``, ``dance-long``, ``slash``, ``kick``. A clip of a held-out style and a held-out
  content goes to the style split. No held-out content has a left/right twin among the training
  contents, so left-right mirroring cannot leak one into training.
- ``clip`` split: the remaining clips, by their index in the archive's sorted clip list (the rule
  the first shipped weights were trained with): index % 10 == 0 test, == 5 validation, else
  training.

Training uses only ``clip``'s training side, which holds no clip, style or content kind of the
other splits' validation or test sides. Choose checkpoints and settings on validation sides only;
report test sides once.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

SPLITS = ("clip", "style", "content")
SIDES = ("train", "val", "test")

HELD_OUT_STYLES: dict[str, tuple[str, ...]] = {
    "val": ("dataset-1:childish", "dataset-2:youthful"),
    "test": ("dataset-1:giant", "dataset-1:chimpira", "dataset-2:exhausted"),
}
HELD_OUT_CONTENTS: dict[str, tuple[str, ...]] = {
    "val": ("dataset-1:punch", "dataset-1:call", "dataset-1:respond"),
    "test": ("dataset-1:dance-short", "dataset-1:dance-long", "dataset-1:slash", "dataset-1:kick"),
}

_NAME = re.compile(r"^(dataset-\d+)_([a-z0-9-]+)_([a-z0-9-]+)_(\d+)$")


@dataclass(frozen=True)
class ClipLabel:
    dataset: str  # "dataset-1"
    content: str  # "walk"
    style: str  # "happy"
    take: int


def label_of(clip: str | Path) -> ClipLabel:
    """The labels in a clip's file name (``dataset-1_walk_happy_001.bvh``)."""
    stem = Path(clip).stem
    m = _NAME.match(stem)
    if m is None:
        raise ValueError(f"clip {stem!r}: not named dataset-N_<content>_<style>_<NNN>")
    return ClipLabel(m.group(1), m.group(2), m.group(3), int(m.group(4)))


def _held(table: dict[str, tuple[str, ...]], dataset: str, value: str) -> str | None:
    for side, items in table.items():
        if f"{dataset}:{value}" in items:
            return side
    return None


def assign(clip: str | Path, index: int) -> tuple[str, str]:
    """(split, side) of a clip; ``index`` is its position in its archive's sorted clip list."""
    lab = label_of(clip)
    side = _held(HELD_OUT_STYLES, lab.dataset, lab.style)
    if side is not None:
        return "style", side
    side = _held(HELD_OUT_CONTENTS, lab.dataset, lab.content)
    if side is not None:
        return "content", side
    return "clip", "test" if index % 10 == 0 else "val" if index % 10 == 5 else "train"


def partition(archives: Iterable[list[Path]]) -> dict[tuple[str, str], list[Path]]:
    """Clips of each archive (sorted within it) -> {(split, side): clips}. The training clips are
    under ``("clip", "train")``; the style and content splits have no training side of their own."""
    out: dict[tuple[str, str], list[Path]] = {(s, side): [] for s in SPLITS for side in SIDES}
    for clips in archives:
        for i, clip in enumerate(sorted(clips, key=lambda p: Path(p).name)):
            out[assign(clip, i)].append(Path(clip))
    return out


def training_clips(parts: dict[tuple[str, str], list[Path]]) -> list[Path]:
    return parts[("clip", "train")]


def evaluation_clips(parts: dict[tuple[str, str], list[Path]], split: str, side: str) -> list[Path]:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if side not in ("val", "test"):
        raise ValueError(f"side must be val or test, got {side!r}")
    return parts[(split, side)]
