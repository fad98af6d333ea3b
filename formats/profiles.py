"""Sensor profiles: the scan patterns of the sensors people own, each from its data sheet.

A profile says where a sensor's rays point in one frame, how often frames come, how far it sees
and how noisy its ranges are. Rays are unit vectors in the sensor frame (x forward, y left, z up;
ROS REP 103). Four kinds of pattern:

- ``grid``: a solid-state beam grid, the same every frame (the paper's SOSLAB ML-X). Its rays are
  exactly ``model.sensor.SensorSpec.beam_directions()``, so the simulator's mlx sessions are the
  ones it has always made.
- ``rings``: a spinning multi-beam LiDAR: ``rows`` lasers at fixed elevations, fired at ``cols``
  azimuths a revolution (Ouster, Hesai, Velodyne). The same rays every frame.
- ``pinhole``: a depth camera, one ray per pixel of a ``cols`` x ``rows`` image through an ideal
  pinhole with the given field of view. The same rays every frame; noise grows with range squared
  (stereo depth error grows as z^2).
- ``rosette``: a non-repeating pattern (Livox): ``lasers`` beams sweep the field of view while the
  head turns, one point every 1 / ``points_per_second`` s, accumulated over the frame. Livox does
  not publish the Mid-360's exact trajectory; this one is a Lissajous-type sweep with the data
  sheet's field of view, point rate and frame rate, whose frequencies are incommensurate, so no
  two frames repeat and the frames together fill the field of view.

Range noise is Gaussian along the ray with std ``range_std + range_std_quadratic * range**2``.
A ray's index in its frame (``beam_index`` in the session file) is ``row * cols + col`` for the
fixed patterns and the firing order within the frame for ``rosette``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

import model.records as records
from model.sensor import SensorSpec

PATTERNS = ("grid", "rings", "pinhole", "rosette")

# Rosette sweep: the head turns ROSETTE_TURN_HZ turns a second, each laser's elevation sweeps
# (triangle wave) ROSETTE_SWEEP_HZ times a second; the ratio is irrational (golden ratio based),
# so the pattern never closes. 555 Hz makes the spacing across sweeps about equal to the spacing
# along them (about 1.3 degrees for the Mid-360's 20,000 points over 360 x 59 degrees in a frame).
ROSETTE_TURN_HZ = 10.0 * (1.0 + 5.0**0.5) / 2.0
ROSETTE_SWEEP_HZ = 392.5 * 2.0**0.5


@dataclass(frozen=True)
class SensorProfile:
    """One sensor's scan pattern, rate, range limits and noise (see the module docstring).

    h_fov_deg: horizontal field of view (360 for spinning sensors), centred on +x.
    v_min_deg, v_max_deg: elevation limits (pinhole: the vertical field of view, centred).
    rows, cols: grid rows x columns, rings x azimuth steps a turn, or image height x width
    (unused by ``rosette``). points_per_second, lasers: the ``rosette`` point rate and beam count.
    """

    name: str
    pattern: str
    rate_hz: float
    h_fov_deg: float
    v_min_deg: float
    v_max_deg: float
    min_range: float
    max_range: float
    range_std: float
    rows: int = 0
    cols: int = 0
    points_per_second: int = 0
    lasers: int = 1
    range_std_quadratic: float = 0.0
    dropout: float = 0.01
    source: str = ""

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"profile {self.name!r}: pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if not (0 < self.rate_hz <= 200):
            raise ValueError(f"profile {self.name!r}: rate_hz must be in (0, 200], got {self.rate_hz!r}")
        if not (0 < self.h_fov_deg <= 360) or not (-90 <= self.v_min_deg < self.v_max_deg <= 90):
            raise ValueError(f"profile {self.name!r}: bad field of view {self.h_fov_deg} x "
                             f"[{self.v_min_deg}, {self.v_max_deg}] deg")
        if not (0 <= self.min_range < self.max_range):
            raise ValueError(f"profile {self.name!r}: need 0 <= min_range < max_range, got "
                             f"{self.min_range}, {self.max_range}")
        if self.pattern == "rosette":
            if self.points_per_second < self.rate_hz or self.lasers < 1:
                raise ValueError(f"profile {self.name!r}: a rosette needs points_per_second and lasers")
        elif self.rows < 1 or self.cols < 1:
            raise ValueError(f"profile {self.name!r}: a {self.pattern} pattern needs rows and cols >= 1")

    # ---- the pattern ---------------------------------------------------------------------

    @property
    def time_varying(self) -> bool:
        """True when the rays differ from frame to frame (they must be cast each frame)."""
        return self.pattern == "rosette"

    @property
    def returns_per_frame(self) -> int:
        """Rays fired a frame (the most returns a frame can hold)."""
        if self.pattern == "rosette":
            return int(round(self.points_per_second / self.rate_hz))
        return self.rows * self.cols

    @property
    def v_centre_deg(self) -> float:
        """Elevation of the middle of the vertical field of view (0 for a symmetric one)."""
        return 0.5 * (self.v_min_deg + self.v_max_deg)

    def ring_elevations_deg(self) -> np.ndarray:
        """(rows,) elevation of each ring, top first, uniformly spaced between the limits."""
        if self.pattern != "rings":
            raise ValueError(f"profile {self.name!r} is a {self.pattern} pattern, not rings")
        return np.linspace(self.v_max_deg, self.v_min_deg, self.rows)

    def angles(self, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth (N,), elevation (N,)) of the rays of frame ``frame``, radians.

        Azimuth is positive to the sensor's left (+y), elevation positive up (+z).
        """
        if self.pattern == "grid":
            az, el = self.spec().beam_angles()
            g_el, g_az = np.meshgrid(el, az, indexing="ij")
            return g_az.ravel(), g_el.ravel()
        if self.pattern == "rings":
            el = np.radians(self.ring_elevations_deg())
            az = ((np.arange(self.cols) + 0.5) / self.cols - 0.5) * np.radians(self.h_fov_deg)
            g_el, g_az = np.meshgrid(el, az, indexing="ij")
            return g_az.ravel(), g_el.ravel()
        if self.pattern == "pinhole":
            d = self._pinhole_directions()
            return np.arctan2(d[:, 1], d[:, 0]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))
        return self._rosette_angles(frame)

    def directions(self, frame: int = 0) -> np.ndarray:
        """Unit ray directions (N, 3) float64 in the sensor frame for frame ``frame``."""
        if self.pattern == "grid":
            return self.spec().beam_directions()
        if self.pattern == "pinhole":
            return self._pinhole_directions()
        az, el = self.angles(frame)
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)

    def focal_px(self) -> tuple[float, float]:
        """Pinhole focal lengths (fx, fy) in pixels from the field of view."""
        fx = 0.5 * self.cols / np.tan(np.radians(self.h_fov_deg) / 2)
        fy = 0.5 * self.rows / np.tan(np.radians(self.v_max_deg - self.v_min_deg) / 2)
        return float(fx), float(fy)

    def _pinhole_directions(self) -> np.ndarray:
        fx, fy = self.focal_px()
        u = np.arange(self.cols) + 0.5 - 0.5 * self.cols  # right of the optical axis, pixels
        v = np.arange(self.rows) + 0.5 - 0.5 * self.rows  # below it
        g_v, g_u = np.meshgrid(v, u, indexing="ij")  # (H, W)
        d = np.stack([np.ones_like(g_u), -g_u / fx, -g_v / fy], axis=-1).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        el0 = np.radians(self.v_centre_deg)  # tilt the camera's axis to the centre of its view
        c, s = np.cos(el0), np.sin(el0)
        return d @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    def _rosette_angles(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        n = self.returns_per_frame
        i = np.arange(n, dtype=np.float64) + float(frame) * n
        t = i / self.points_per_second  # (N,) firing times, s
        laser = np.arange(n) % self.lasers
        turn = ROSETTE_TURN_HZ * t + laser / self.lasers
        phase = ROSETTE_SWEEP_HZ * t + laser / (2.0 * self.lasers)
        tri = 2.0 * np.abs(2.0 * (phase - np.floor(phase + 0.5))) - 1.0  # triangle wave in [-1, 1]
        half_h = np.radians(self.h_fov_deg) / 2
        az = (turn - np.floor(turn)) * 2 * half_h - half_h
        el = np.radians(self.v_centre_deg + 0.5 * (self.v_max_deg - self.v_min_deg) * tri)
        return az, el

    def angular_spacing_deg(self) -> tuple[float, float]:
        """Typical (azimuth, elevation) spacing of neighbouring rays in one frame, degrees."""
        v_span = self.v_max_deg - self.v_min_deg
        if self.pattern == "grid":
            return self.h_fov_deg / self.cols, v_span / self.rows
        if self.pattern == "rings":
            return self.h_fov_deg / self.cols, v_span / max(self.rows - 1, 1)
        if self.pattern == "pinhole":
            return self.h_fov_deg / self.cols, v_span / self.rows
        s = float(np.sqrt(self.h_fov_deg * v_span / self.returns_per_frame))
        return s, s

    # ---- what the rest of the code reads -------------------------------------------------

    def spec(self) -> SensorSpec:
        """A ``SensorSpec`` with this profile's rate and range limits (and, for ``grid``, its grid).

        For the other patterns the grid fields describe the field of view only; their rays are
        not that grid (the per-beam background does not apply to them).
        """
        if self.pattern == "grid":
            return SensorSpec(h_fov_deg=self.h_fov_deg, v_fov_deg=self.v_max_deg - self.v_min_deg,
                              rows=self.rows, cols=self.cols, rate_hz=self.rate_hz,
                              max_range=self.max_range, min_range=self.min_range)
        rows = self.rows if self.rows else 1
        cols = self.cols if self.cols else self.returns_per_frame
        return SensorSpec(h_fov_deg=self.h_fov_deg, v_fov_deg=self.v_max_deg - self.v_min_deg, rows=rows,
                          cols=cols, rate_hz=self.rate_hz, max_range=self.max_range, min_range=self.min_range)

    def range_noise_std(self, r: np.ndarray) -> np.ndarray:
        """Range noise std (m) at ranges r (m)."""
        return self.range_std + self.range_std_quadratic * np.square(r)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> SensorProfile:
        return records.from_json(cls, text)


PROFILES: dict[str, SensorProfile] = {
    p.name: p
    for p in (
        # SOSLAB ML-X as the MOVIN paper (sec. 3) describes it: 56 x 192 beams over 120 x 35 deg at
        # 20 Hz; ranges as the simulator has always used (0.1-12 m, 1.5 cm noise).
        SensorProfile("mlx", "grid", 20.0, 120.0, -17.5, 17.5, 0.1, 12.0, 0.015, rows=56, cols=192,
                      source="MOVIN (PG 2023) sec. 3; SOSLAB ML-X product page"),
        # Livox Mid-360 user manual v1.0 (2023.01), Specifications: FOV 360 x -7..52 deg,
        # 200,000 points/s (first return), 10 Hz typical frame rate, blind zone 0.1 m, 40 m at 10 %
        # reflectivity, range precision <= 2 cm (1 sigma at 10 m), non-repetitive scanning.
        SensorProfile("mid360", "rosette", 10.0, 360.0, -7.0, 52.0, 0.1, 40.0, 0.02,
                      points_per_second=200_000, lasers=4,
                      source="Livox Mid-360 User Manual v1.0 (2023.01), Specifications"),
        # Ouster OS1-64 (Rev 7 data sheet): 64 channels uniformly over 45 deg (+22.5..-22.5),
        # 360 deg, 1024 columns at 10/20 Hz (2048 at 10 Hz); minimum range 0.5 m; range
        # precision about 1-3 cm (1 sigma). 1024 x 20 Hz here.
        SensorProfile("os1-64", "rings", 20.0, 360.0, -22.5, 22.5, 0.5, 100.0, 0.015, rows=64, cols=1024,
                      source="Ouster OS1 Rev 7 data sheet (64 channels, 45 deg uniform, 1024x20 mode)"),
        # Hesai QT128C2X user manual (Q03-en-220810), 1.4 Specifications: 128 channels over
        # 105.2 deg (-52.6..+52.6), 360 deg at 0.4 deg azimuth (900 columns), 10 Hz, blind zone
        # 0.05 m, 50 m range, precision 2 cm (1 sigma). The rings are spaced uniformly here; the
        # real channel table (the manual's appendix) is close to, not exactly, uniform.
        SensorProfile("qt128", "rings", 10.0, 360.0, -52.6, 52.6, 0.05, 50.0, 0.02, rows=128, cols=900,
                      source="Hesai QT128C2X User Manual Q03-en-220810, 1.4 Specifications"),
        # Velodyne VLP-16 (Puck) data sheet: 16 channels at 2 deg over +-15 deg, 360 deg, 10 Hz at
        # 0.2 deg azimuth (1800 columns), up to 100 m, range accuracy +-3 cm.
        SensorProfile("vlp16", "rings", 10.0, 360.0, -15.0, 15.0, 0.5, 100.0, 0.015, rows=16, cols=1800,
                      source="Velodyne VLP-16 data sheet (63-9229 Rev-H)"),
        # Intel RealSense D455 data sheet: depth FOV 87 x 58 deg, 30 fps at 848x480 or less (424x240
        # here, a supported depth mode), ideal range 0.6-6 m, depth RMS error < 2 % at 4 m (the
        # quadratic term below gives 2 % at 4 m).
        SensorProfile("d455", "pinhole", 30.0, 87.0, -29.0, 29.0, 0.6, 6.0, 0.002, rows=240, cols=424,
                      range_std_quadratic=0.005, dropout=0.02,
                      source="Intel RealSense D400 series data sheet (rev. 013), D455 depth module"),
        # Azure Kinect DK hardware specification, NFOV unbinned: 640x576, 75 x 65 deg, 30 fps,
        # 0.5-3.86 m, random error std <= 17 mm.
        SensorProfile("kinect-nfov", "pinhole", 30.0, 75.0, -32.5, 32.5, 0.5, 3.86, 0.008, rows=576, cols=640,
                      range_std_quadratic=0.0006, dropout=0.02,
                      source="Azure Kinect DK hardware specification, depth camera NFOV unbinned"),
    )
}

DEFAULT_PROFILE = "mlx"


def get_profile(name: str | SensorProfile | None) -> SensorProfile:
    """The profile called ``name`` (None: the default, ``mlx``); a profile passes through."""
    if isinstance(name, SensorProfile):
        return name
    if name is None:
        name = DEFAULT_PROFILE
    if name not in PROFILES:
        raise ValueError(f"unknown sensor profile {str(name)[:64]!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]


def grid_profile(spec: SensorSpec) -> SensorProfile:
    """The ``grid`` profile of a solid-state beam grid (``SensorSpec()``: exactly ``mlx``)."""
    if spec == PROFILES["mlx"].spec():
        return PROFILES["mlx"]
    half = spec.v_fov_deg / 2
    return SensorProfile("grid", "grid", spec.rate_hz, spec.h_fov_deg, -half, half, spec.min_range,
                         spec.max_range, PROFILES["mlx"].range_std, rows=spec.rows, cols=spec.cols,
                         source="a custom SensorSpec grid")


def session_profile(session: dict) -> SensorProfile:
    """The profile a session file was simulated with (files from before profiles: ``mlx``)."""
    if "sensor_profile" in session:
        return SensorProfile.from_json(str(session["sensor_profile"]))
    return PROFILES[DEFAULT_PROFILE]
