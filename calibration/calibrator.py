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

GROUND_PARAMS = ("distance_threshold", "ransac_n", "num_iterations")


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
        is not refitted (the ground when only the background is captured, and vice versa).

        kind: the background model, ``auto`` (the per-beam model for a fixed grid matching the
        sensor spec, spherical bins otherwise), ``beam``, ``voxel`` or ``spherical``
        (``calibration.pattern.choose_background``). profile: the ``sim.profiles`` name the sensor
        gave, or None: then the pattern is read off the frames. A known profile also gives the
        calibration its ``SensorSpec`` (rate, range limits) when the background is fitted, the
        ray-by-ray ground of fixed rings and pixels (``ground_for_profile``) and, for a sparse
        pattern, the clustering's ``segment`` parameters (``segment_parameters``; a value the
        calibration already has wins).
        """
        from calibration.ground import estimate_ground
        from calibration.pattern import BACKGROUND_KINDS, choose_background
        from calibration.spherical import ground_for_profile, segment_parameters
        from calibration.store import Calibration

        unknown = set(params) - set(GROUND_PARAMS)
        if unknown:
            raise CalibrationError(f"unknown calibration parameters {sorted(unknown)}")
        if background and kind not in BACKGROUND_KINDS:
            raise CalibrationError(f"background kind {kind!r} is not one of {', '.join(BACKGROUND_KINDS)}")
        sensor_profile = resolve_profile(profile)
        calibration = base if base is not None else Calibration(sensor_id=sensor)
        if sensor_profile is not None and background:
            calibration = dataclasses.replace(calibration, sensor=sensor_profile.spec())
        if ground:
            estimate = (estimate_ground(frames, **params) if sensor_profile is None
                        else ground_for_profile(frames, sensor_profile, **params))
            calibration = calibration.with_ground(estimate, **params)
        elif not calibration.has_ground:
            raise CalibrationError(f"sensor {sensor!r} has no ground calibration to add a background to")
        if background:
            choice = choose_background(frames, kind, spec=calibration.sensor, profile=sensor_profile)
            calibration = calibration.with_background(choice.model.fit(frames))
            sections: dict[str, dict] = {"background": choice.record}
            if sensor_profile is not None:
                sections["sensor_profile"] = {"name": sensor_profile.name}
            segment = segment_parameters(choice.pattern) if choice.pattern is not None else {}
            if segment:
                sections["segment"] = {**segment, **calibration.parameters.get("segment", {})}
            calibration = calibration.with_parameters(**sections)
        return self.save(sensor, calibration)


def resolve_profile(name: str | None):
    """The ``sim.profiles.SensorProfile`` called ``name`` (None: None); CalibrationError naming the
    known ones otherwise."""
    if name is None:
        return None
    from sim.profiles import get_profile

    try:
        return get_profile(str(name))
    except ValueError as e:
        raise CalibrationError(str(e)) from None
