"""``Calibrator``: the calibration files of every sensor, fitted, validated and persisted.

One ``<sensor>.json`` (+ background ``.npz``) per sensor under a folder (``calibration.store``),
fitted from captured frames (``fit``) or replaced by a document (``from_document``, the server's
``PUT .../calibration``). The server's sessions hold one; nothing here knows about HTTP.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calibration.errors import CalibrationError

if TYPE_CHECKING:  # the store, the fits and the segmenter load Open3D: when first used, not at import
    from calibration.store import Calibration

log = logging.getLogger(__name__)

class Calibrator:
    """Fits, validates and persists the calibration of each sensor under ``directory``."""

    def __init__(self, directory: str | Path, n_points: int = 256) -> None:
        self.directory = Path(directory)
        self.n_points = n_points  # what the model takes per frame (set from the estimator at start-up)

    def path(self, sensor: str) -> Path:
        return self.directory / f"{sensor}.json"

    def load(self, sensor: str) -> Calibration | None:
        """The stored calibration of ``sensor``, or None (missing or unreadable: logged)."""
        from calibration.store import Calibration

        path = self.path(sensor)
        if not path.exists():
            return None
        try:
            return Calibration.load(path)
        except CalibrationError as e:
            log.warning("calibration of %s at %s not loaded: %s", sensor, path, e)
            return None

    def save(self, sensor: str, calibration: Calibration) -> Calibration:
        self.directory.mkdir(parents=True, exist_ok=True)
        calibration.save(self.path(sensor))
        return calibration

    def delete(self, sensor: str) -> bool:
        path = self.path(sensor)
        existed = path.exists()
        for p in (path, path.with_name(path.stem + ".background.npz")):
            p.unlink(missing_ok=True)
        return existed

    def from_document(self, sensor: str, document: dict[str, Any]) -> Calibration:
        """Validate a calibration document (raises CalibrationError naming the problem).

        Beyond ``Calibration.from_dict``, the segmenter is built and run once on a one-point frame,
        so parameters that load but cannot run (wrong types, absurd sizes) are refused here, with a
        422, rather than failing on every live frame.
        """
        from calibration.segment import Segmenter
        from calibration.store import Calibration

        try:
            calibration = dataclasses.replace(Calibration.from_dict(document), sensor_id=sensor)
        except CalibrationError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as e:
            raise CalibrationError(f"calibration document is malformed: {type(e).__name__}: {e}") from None
        try:
            segmenter = Segmenter(calibration)
        except Exception as e:  # noqa: BLE001 - whatever breaks, the document is what is wrong
            raise CalibrationError(f"calibration does not run: {type(e).__name__}: {e}") from None
        if segmenter.config.n_points != self.n_points:
            raise CalibrationError(f"calibration parameters.segment.n_points is {segmenter.config.n_points!r}; "
                                   f"the model takes {self.n_points} points a frame")
        try:
            segmenter.apply(np.zeros((1, 3), np.float32))
        except Exception as e:  # noqa: BLE001 - whatever breaks, the document is what is wrong
            raise CalibrationError(f"calibration does not run: {type(e).__name__}: {e}") from None
        return calibration

    def fit(self, sensor: str, frames: list[np.ndarray], *, base: Calibration | None = None, ground: bool = True,
            background: bool = False, kind: str = "auto", profile: str | None = None,
            **params: Any) -> Calibration:
        """A new calibration from ``frames`` (each (N, 3) sensor points), saved; ``base`` keeps what
        is not refitted (the ground when only the background is captured, and vice versa). The
        policy is ``calibration.policy.calibrate``'s, the one every offline command uses: kind
        (``auto``, ``beam``, ``voxel``, ``spherical``), profile (the ``formats.profiles`` name the
        sensor gave, or None: the pattern is read off the frames) and the ground parameters are
        its."""
        from calibration.policy import calibrate

        return self.save(sensor, calibrate(frames, base=base, sensor_id=sensor, ground=ground,
                                           background=background, kind=kind, profile=profile, **params))
