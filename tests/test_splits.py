"""The honest splits: no clip, style or content kind shared between a held-out side and training."""

import json
from pathlib import Path

import pytest

from model.splits import HELD_OUT_CONTENTS, HELD_OUT_STYLES, assign, label_of, partition

ROOT = Path(__file__).resolve().parents[1]
SHARED_MOTION = ROOT.parent / "shared" / "motion" / "bandai-namco"


def _names(dataset: str, contents, styles, takes=3) -> list[Path]:
    return [Path(f"{dataset}_{c}_{s}_{t:03d}.bvh") for c in contents for s in styles for t in range(1, takes + 1)]


def test_labels_come_from_the_file_name():
    lab = label_of("dataset-1_walk-back_not-confident_012.bvh")
    assert (lab.dataset, lab.content, lab.style, lab.take) == ("dataset-1", "walk-back", "not-confident", 12)
    with pytest.raises(ValueError, match="not named"):
        label_of("walk.bvh")


def test_clip_split_rule_for_clips_not_held_out():
    sides = [assign("dataset-1_walk_happy_001.bvh", i)[1] for i in range(11)]
    assert sides == ["test"] + ["train"] * 4 + ["val"] + ["train"] * 4 + ["test"]
    assert assign("dataset-1_walk_giant_001.bvh", 3) == ("style", "test")
    assert assign("dataset-2_run_youthful_004.bvh", 3) == ("style", "val")
    assert assign("dataset-1_slash_happy_001.bvh", 3) == ("content", "test")
    assert assign("dataset-1_punch_happy_001.bvh", 3) == ("content", "val")
    # a held-out style and a held-out content: the style split takes it
    assert assign("dataset-1_slash_giant_001.bvh", 3) == ("style", "test")


def _check_disjoint(parts):
    train = parts[("clip", "train")]
    train_names = {p.name for p in train}
    train_styles = {(label_of(p).dataset, label_of(p).style) for p in train}
    train_contents = {(label_of(p).dataset, label_of(p).content) for p in train}
    seen = set()
    for key, clips in parts.items():
        names = {p.name for p in clips}
        assert not names & seen, f"{key} shares clips with another side"
        seen |= names
        if key == ("clip", "train"):
            continue
        assert not names & train_names
        if key[0] == "style":
            assert not {(label_of(p).dataset, label_of(p).style) for p in clips} & train_styles
        if key[0] == "content":
            assert not {(label_of(p).dataset, label_of(p).content) for p in clips} & train_contents
    held_styles = {s for side in HELD_OUT_STYLES.values() for s in side}
    held_contents = {c for side in HELD_OUT_CONTENTS.values() for c in side}
    for p in train:
        lab = label_of(p)
        assert f"{lab.dataset}:{lab.style}" not in held_styles
        assert f"{lab.dataset}:{lab.content}" not in held_contents


def test_training_side_shares_no_clip_style_or_content_with_held_out_sides():
    d1 = _names("dataset-1", ["walk", "run", "slash", "kick", "punch", "call"],
                ["normal", "happy", "giant", "chimpira", "childish"])
    d2 = _names("dataset-2", ["walk", "wave-left-hand"], ["normal", "exhausted", "youthful"], takes=6)
    parts = partition([d1, d2])
    assert sum(len(v) for v in parts.values()) == len(d1) + len(d2)
    assert parts[("style", "test")] and parts[("content", "test")] and parts[("clip", "test")]
    _check_disjoint(parts)


@pytest.mark.dataset
def test_the_shared_data_splits_as_declared(shared_clips):
    """On the real archives: disjoint sides, and the names agree with the archive's own labels."""
    from evaluation.dataset import find_clips

    parts = find_clips(SHARED_MOTION, ROOT / "data")
    _check_disjoint(parts)
    for key in (("style", "val"), ("style", "test"), ("content", "val"), ("content", "test"), ("clip", "test")):
        assert parts[key], f"{key} is empty"
    for clip in [c for v in parts.values() for c in v][::40]:
        meta = json.loads(clip.with_suffix(".json").read_text())
        cfg = clip.parent.parent / "cfg"
        contents = cfg.joinpath("content_label.txt").read_text().split()
        styles = cfg.joinpath("style_label.txt").read_text().split()
        lab = label_of(clip)
        assert contents[meta["content"]] == f"{lab.dataset}_{lab.content}"
        assert styles[meta["style"]] == f"{lab.dataset}_{lab.style}"
