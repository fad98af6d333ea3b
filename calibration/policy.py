"""The one calibration policy: empty-room frames and what is known of the sensor -> a ``Calibration``.

Every caller turns empty frames into a calibration with ``calibrate``: the live server
(``Calibrator.fit``, which saves what it returns), ``movin calibrate``, ``movin infer``, ``movin
evaluate``, ``movin bench``, the dataset builder and this package's own evaluation. So the same
frames of the same sensor calibrate the same way live and offline. What is known of the sensor is
its ``formats.profiles`` profile when it said which it is (a driver's ``?profile=``, a session
file's ``sensor_profile``), else only its ``SensorSpec``, and then the pattern is read off the
frames (``calibration.pattern``). From that the policy picks:

- the ground: ``estimate_ground`` on the frames; a fixed pattern other than the ML-X grid (rings,
  depth pixels) on its ray-by-ray median frame, each ray weighted by its noise when the noise
  grows with range (``ground_for_profile``);
- the background: the per-beam model for a fixed grid that matches the spec, spherical bins sized
  for the pattern otherwise (``choose_background``); the per-beam model is refused for a pattern
  that is no grid;
- the segmentation parameters a sparse or noisy pattern needs (``segment_parameters``).

The calibration's ``parameters`` record the choice: ``sensor_profile``, ``background`` (what was
asked, what was chosen and from what) and ``segment``. docs/calibration.md gives the figures.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.background import BeamBackground, VoxelBackground
from calibration.errors import CalibrationError
from calibration.frames import mean_frame
from calibration.ground import estimate_ground
from calibration.pattern import estimate_pattern, on_grid
from calibration.spherical import for_pattern
from calibration.store import Calibration
from model.sensor import SensorSpec

GROUND_PARAMS = ("distance_threshold", "ransac_n", "num_iterations")
BACKGROUND_KINDS = ("auto", "beam", "voxel", "spherical")


def calibrate(frames, *, base: Calibration | None = None, sensor_id: str = "lidar0", ground: bool = True,
              background: bool = True, kind: str = "auto", profile: Any = None, spec: SensorSpec | None = None,
              ground_frames=None, **ground_params: Any) -> Calibration:
    """A calibration from empty-room ``frames`` (each (N, 3) sensor points); nothing is saved.

    base: the calibration whose other half is kept (the ground when only the background is fitted,
    and vice versa); else a new one for ``sensor_id`` and ``spec`` (default ``SensorSpec()``, the
    ML-X). ground, background: which halves to fit. kind: ``auto``, ``beam``, ``voxel`` or
    ``spherical`` (``choose_background``). profile: a ``formats.profiles`` name or profile, or None
    (the pattern is read off the frames); a profile also gives the calibration its ``SensorSpec``
    (rate, range limits) when the background is fitted. ground_frames: the frames the ground is
    fitted on, when not ``frames``. ground_params: ``estimate_ground``'s (``GROUND_PARAMS``),
    recorded in ``parameters.ground``. Raises ``CalibrationError`` naming what is wrong.
    """
    unknown = set(ground_params) - set(GROUND_PARAMS)
    if unknown:
        raise CalibrationError(f"unknown calibration parameters {sorted(unknown)}")
    if background and kind not in BACKGROUND_KINDS:
        raise CalibrationError(f"background kind {kind!r} is not one of {', '.join(BACKGROUND_KINDS)}")
    sensor_profile = resolve_profile(profile)
    calibration = base if base is not None else Calibration(sensor_id=sensor_id, sensor=spec or SensorSpec())
    if sensor_profile is not None and background:
        calibration = dataclasses.replace(calibration, sensor=sensor_profile.spec())
    if ground:
        on = frames if ground_frames is None else ground_frames
        estimate = (estimate_ground(on, **ground_params) if sensor_profile is None
                    else ground_for_profile(on, sensor_profile, **ground_params))
        calibration = calibration.with_ground(estimate, **ground_params)
    elif not calibration.has_ground:
        raise CalibrationError(f"sensor {calibration.sensor_id!r} has no ground calibration to add a background to")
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
    return calibration


def session_profile_of(session) -> Any:
    """The profile a session file (``formats.session_file.SessionFile``) was simulated with, or None
    for files from before profiles (their ``SensorSpec`` says the grid)."""
    if session is None or "sensor_profile" not in session:
        return None
    from formats.profiles import session_profile

    return session_profile(session.arrays)


def calibrate_session(frames, session=None, **kwargs: Any) -> Calibration:
    """``calibrate`` for empty-room frames of a session file (or None): its profile when it names
    one, else its sensor spec."""
    spec = session.sensor if session is not None else None
    return calibrate(frames, profile=session_profile_of(session), spec=spec, **kwargs)


def resolve_profile(profile: Any):
    """The ``formats.profiles.SensorProfile`` called ``profile`` (a profile passes through, None is
    None); CalibrationError naming the known ones otherwise."""
    if profile is None:
        return None
    from formats.profiles import SensorProfile, get_profile

    if isinstance(profile, SensorProfile):
        return profile
    try:
        return get_profile(str(profile))
    except ValueError as e:
        raise CalibrationError(str(e)) from None


@dataclass(frozen=True)
class BackgroundChoice:
    """What ``choose_background`` picked: an unfitted ``model``, the ``pattern`` it was sized for
    (a profile or an ``EstimatedPattern``; None for the per-beam and voxel models) and ``record``,
    the calibration's ``parameters.background`` section (``{"requested", "kind", ...}``)."""

    model: Any
    pattern: Any
    record: dict


def choose_background(frames, kind: str, *, spec: SensorSpec, profile: Any = None) -> BackgroundChoice:
    """The background model of ``kind`` for these empty-room frames (each (N, 3) sensor points).

    kind: ``auto`` (the per-beam model when the sensor is a fixed grid matching ``spec``, spherical
    bins otherwise), ``beam`` (refused for a profile that is no grid), ``voxel`` or ``spherical``. profile: the sensor's
    ``formats.profiles.SensorProfile`` when it said which it is (the choice and the bins come from it),
    else None (they come from the frames: ``on_grid``, ``estimate_pattern``).
    """
    if kind not in BACKGROUND_KINDS:
        raise CalibrationError(f"background kind {kind!r} is not one of {', '.join(BACKGROUND_KINDS)}")
    told = "profile" if profile is not None else "frames"
    if kind == "beam":
        if profile is not None and profile.pattern != "grid":
            raise CalibrationError(f"the per-beam background needs a fixed beam grid; sensor profile "
                                   f"{profile.name!r} is a {profile.pattern} pattern (use kind auto or spherical)")
        return BackgroundChoice(BeamBackground(spec), None, {"requested": kind, "kind": "beam"})
    if kind == "voxel":
        return BackgroundChoice(VoxelBackground(), None, {"requested": kind, "kind": "voxel"})
    if kind == "auto":
        grid = (profile.pattern == "grid" and profile.spec() == spec) if profile is not None else on_grid(frames, spec)
        if grid:
            return BackgroundChoice(BeamBackground(spec), None,
                                    {"requested": kind, "kind": "beam", "pattern_from": told})
    pattern = profile if profile is not None else estimate_pattern(frames, min_range=spec.min_range)
    model = for_pattern(pattern)
    az, el = pattern.angular_spacing_deg()
    return BackgroundChoice(model, pattern, {
        "requested": kind, "kind": "spherical", "pattern_from": told, "pattern": str(pattern.pattern),
        "spacing_deg": [float(az), float(el)], "az_bin_deg": model.az_bin_deg, "el_bin_deg": model.el_bin_deg})


def ground_for_profile(frames, profile, **ground_params):
    """``estimate_ground`` for a profile. A fixed pattern other than the ML-X grid (rings, depth
    pixels) fires along the same rays every frame, so its frames are first reduced to their
    ray-by-ray median (``mean_frame``), which cuts the range noise by about the square root of
    the frame count; the ML-X grid keeps its tuned raw estimate, and a non-repeating pattern has
    no ray to take twice. A profile whose noise grows with range (the depth cameras) has its plane
    refined with each ray weighted by its noise (``range_std``, ``range_std_quadratic`` of
    ``estimate_ground``), so the far floor's noise does not tilt it. The figures:
    docs/results/choices.md."""
    if getattr(profile, "range_std_quadratic", 0.0) > 0:
        # noise that grows with range (a depth camera's): each ray weighed by its noise
        # (calibration.ground.refine_plane_rays); a constant noise keeps orthogonal least squares
        ground_params.setdefault("range_std", profile.range_std)
        ground_params.setdefault("range_std_quadratic", profile.range_std_quadratic)
    if profile.pattern in ("rings", "pinhole"):
        try:
            return estimate_ground([mean_frame(frames)], **ground_params)
        except CalibrationError:
            # One point a ray can leave too few on a floor seen only far away, by the lowest ring
            # of a sensor mounted level: the frames as they are.
            pass
    return estimate_ground(frames, **ground_params)


DEFAULT_EPS = 0.15  # calibration.segment.SegmentConfig.eps, m
SPARSE_DEG = 0.9  # a pattern whose rays are farther apart than this (degrees) is sparse
NOISY_AT_4M = 0.04  # m: a pattern whose range noise at 4 m is above this regrows the person


def segment_parameters(profile) -> dict:
    """Segmentation parameters a pattern needs beyond the defaults (tuned on the ML-X's 0.63
    degree grid), else none.

    Sparse (rays more than 0.9 degrees apart: a VLP-16's 2 degree rings, a Mid-360's 1 degree
    frame): DBSCAN's neighbourhood grows to 3 ray spacings at 5 m (at most 30 cm; with 15 cm the
    person falls apart ring by ring), and a cluster of 8 returns may be a person (a Mid-360 sees
    40-70 returns on a person 4.5 m away, so an arm is a handful).

    Noisy (range noise above ``NOISY_AT_4M`` at 4 m: the D455's 2 %): the returns within
    ``regrow_radius`` = that noise of the person join it (``Segmenter._regrow``): the background
    margin, two noise widths, hides the lower legs against the floor behind them.
    """
    params: dict = {}
    spacing = max(profile.angular_spacing_deg())
    if spacing > SPARSE_DEG:
        params.update(eps=float(np.clip(3.0 * 5.0 * np.radians(spacing), DEFAULT_EPS, 0.3)), min_cluster_points=8)
    # a pattern estimated from frames (calibration.pattern.EstimatedPattern) has no noise model
    noise = float(profile.range_noise_std(4.0)) if hasattr(profile, "range_noise_std") else 0.0
    if noise > NOISY_AT_4M:
        params["regrow_radius"] = round(min(noise, 0.1), 3)
    return params


def segment_eps(profile) -> float:
    """DBSCAN's neighbourhood (m) ``calibrate`` gives a pattern."""
    return float(segment_parameters(profile).get("eps", DEFAULT_EPS))
