"""Frozen dataclasses read back from JSON: every field by name, an unknown key refused by name.

The one reader of the small records that travel in files and messages (``SensorSpec``,
``SensorProfile``, ``BodyShape``, ``Phenotype``, ``MovinConfig``), so each refuses what it does
not know the same way. Pure Python: part of the kinematics core.
"""

from __future__ import annotations

import json
from dataclasses import fields
from typing import Any, TypeVar

T = TypeVar("T")


def from_dict(cls: type[T], data: Any, *, ignore: tuple[str, ...] = ()) -> T:
    """``cls(**data)`` for a dict whose keys are ``cls``'s fields (those in ``ignore`` dropped);
    ValueError naming the unknown keys, or saying that ``data`` is not an object."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {str(data)[:80]!r}")
    data = {k: v for k, v in data.items() if k not in ignore}
    unknown = set(data) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    return cls(**data)


def from_json(cls: type[T], text: str) -> T:
    """``from_dict`` of a JSON text."""
    return from_dict(cls, json.loads(text))
