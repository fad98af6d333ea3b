"""Random set-ups for the dataset builder: one draw of body, mount, room and sensor noise.

`simulate_session(motion, **dataset_variations(rng))` simulates the clip in a fresh set-up.
The ranges follow the product's use: the sensor 0.5–1.8 m high, the performer 2–5 m away.
"""

from __future__ import annotations

import numpy as np

from sim.body import BodyShape

VARIATION_RANGES: dict[str, tuple[float, float]] = {
    "sensor_height": (0.5, 1.8),  # m above the floor
    "distance": (2.0, 5.0),  # m from the clip's mean pelvis position
    "pitch_offset_deg": (-3.0, 3.0),  # on top of the pitch that centres the body
    "roll_deg": (-3.0, 3.0),  # a mount is never quite level
    "yaw_offset_deg": (-15.0, 15.0),  # the performer is not always in the middle of the view
    "noise_std": (0.008, 0.02),  # m, Gaussian range noise
    "dropout": (0.0, 0.03),  # any return lost
    "body_dropout": (0.0, 0.35),  # returns from the body lost (dark or matte clothing)
}


def dataset_variations(rng: np.random.Generator, profile=None) -> dict:
    """Keyword arguments for `simulate_session`: seed, body (a random BodyShape), mount, noise, room.

    The heading is left to the seed (so a long walk never passes through the sensor) and the
    room is "random" (drawn from the seed as well). profile: a sensor profile (`formats.profiles`
    name or profile) to simulate instead of the ML-X; its range noise scales the drawn noise
    (the ranges above are the ML-X's 1.5 cm), and the draws are the same as without it.
    """
    draw = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in VARIATION_RANGES.items()}
    out = {
        "seed": int(rng.integers(0, 2**31 - 1)),
        "body": BodyShape.random(rng),
        "room": "random",
        **draw,
    }
    if profile is not None:
        from formats.profiles import PROFILES, get_profile

        profile = get_profile(profile)
        out["profile"] = profile.name
        out["noise_std"] *= profile.range_std / PROFILES["mlx"].range_std
    return out
