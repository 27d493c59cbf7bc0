"""Weather and light: a small pytree of rendering parameters, drawn once per episode.

The paper (like TransFuser's LongSet6) runs every route under one of 6
weathers x 6 daylight settings. CARLA's presets are not reproduced; these are
stand-ins with the same roles:

  weathers:  clear, cloudy, wet, mid_rain, hard_rain, fog
  daylights: noon, morning, afternoon, dusk, twilight, night

Weather sets cloudiness (dims the sun, greys the sky), fog density
(exponential haze towards the fog colour), rain (per-pixel noise and bright
streak speckles on the camera) and wetness (darker, more uniform ground).
Daylight sets the sun's altitude and azimuth (world frame), its intensity,
the ambient light, the sky colours and whether headlights are on (night).
All fields are arrays, so conditions can differ per env under vmap.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np


@flax.struct.dataclass
class Conditions:
  """Weather and light of one episode."""

  cloudiness: jax.Array  # [] in [0, 1]
  fog_density: jax.Array  # [] 1/m, haze extinction coefficient
  rain: jax.Array  # [] in [0, 1], camera noise and streaks
  wetness: jax.Array  # [] in [0, 1], darkens the ground
  sun_altitude: jax.Array  # [] rad above the horizon (< 0 at night)
  sun_azimuth: jax.Array  # [] rad, world frame, counter-clockwise from +x
  sun_intensity: jax.Array  # [] direct light, >= 0
  ambient: jax.Array  # [] diffuse light, >= 0
  sky_zenith: jax.Array  # [3] RGB in [0, 1], sky colour straight up
  sky_horizon: jax.Array  # [3] RGB in [0, 1], sky colour at the horizon
  headlights: jax.Array  # [] in [0, 1], ego headlight strength


WEATHER_NAMES = ("clear", "cloudy", "wet", "mid_rain", "hard_rain", "fog")
DAYLIGHT_NAMES = ("noon", "morning", "afternoon", "dusk", "twilight", "night")

# name: (cloudiness, fog density 1/m, rain, wetness)
_WEATHERS = {
    "clear": (0.0, 0.002, 0.0, 0.0),
    "cloudy": (0.8, 0.004, 0.0, 0.0),
    "wet": (0.4, 0.004, 0.0, 0.8),
    "mid_rain": (0.8, 0.008, 0.5, 0.9),
    "hard_rain": (1.0, 0.015, 1.0, 1.0),
    "fog": (0.6, 0.045, 0.0, 0.2),
}
# name: (sun altitude deg, sun azimuth deg, sun intensity, ambient, zenith RGB, horizon RGB, headlights)
_DAYLIGHTS = {
    "noon": (70.0, 30.0, 0.75, 0.45, (0.25, 0.45, 0.85), (0.70, 0.80, 0.95), 0.0),
    "morning": (25.0, 100.0, 0.65, 0.40, (0.35, 0.50, 0.80), (0.85, 0.80, 0.75), 0.0),
    "afternoon": (35.0, 250.0, 0.65, 0.40, (0.30, 0.48, 0.82), (0.80, 0.82, 0.88), 0.0),
    "dusk": (6.0, 280.0, 0.45, 0.28, (0.25, 0.25, 0.50), (0.95, 0.55, 0.30), 0.3),
    "twilight": (-4.0, 290.0, 0.0, 0.16, (0.10, 0.10, 0.28), (0.45, 0.30, 0.35), 0.8),
    "night": (-30.0, 0.0, 0.0, 0.05, (0.01, 0.01, 0.04), (0.05, 0.05, 0.10), 1.0),
}


def make_conditions(weather: str = "clear", daylight: str = "noon") -> Conditions:
  """The named weather and daylight preset."""
  cloud, fog, rain, wet = _WEATHERS[weather]
  alt, az, sun, ambient, zenith, horizon, lights = _DAYLIGHTS[daylight]
  f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
  return Conditions(cloudiness=f(cloud), fog_density=f(fog), rain=f(rain), wetness=f(wet),
                    sun_altitude=f(np.radians(alt)), sun_azimuth=f(np.radians(az)), sun_intensity=f(sun),
                    ambient=f(ambient), sky_zenith=f(zenith), sky_horizon=f(horizon), headlights=f(lights))


def conditions_table() -> Conditions:
  """All 36 presets stacked, index = weather_index * 6 + daylight_index: every field [36, ...]."""
  items = [make_conditions(w, d) for w in WEATHER_NAMES for d in DAYLIGHT_NAMES]
  return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


NUM_CONDITIONS = len(WEATHER_NAMES) * len(DAYLIGHT_NAMES)


def select_conditions(index: jax.Array) -> Conditions:
  """Preset number `index` ([] int32 in [0, 36)) of `conditions_table`; jittable."""
  return jax.tree.map(lambda x: x[index], conditions_table())


def sample_conditions(rng: jax.Array) -> Conditions:
  """One of the 36 presets, uniformly."""
  return select_conditions(jax.random.randint(rng, (), 0, NUM_CONDITIONS))
