"""Shared fixtures: tiny-preset sensors and their compiled functions (compiled once per session)."""

import jax
import pytest

from mfjax.configs import get_config
from mfjax.sensors import SensorConfig, render_camera, render_frame
from mfjax.sensors.scene import GROUND_ROAD, flat_ground


@pytest.fixture(scope="session")
def tiny():
  return get_config("tiny")


@pytest.fixture(scope="session")
def sensors(tiny):
  return SensorConfig(tiny)


@pytest.fixture(scope="session")
def road_ground():
  return flat_ground(GROUND_ROAD, size_m=1000.0, resolution=2.0)


@pytest.fixture(scope="session")
def frame_fn(sensors):
  """jit(render_frame) for any ground map (a pytree argument, so one compile per shape)."""
  return jax.jit(lambda scene, ground, cond, rng: render_frame(scene, ground, cond, rng, sensors))


@pytest.fixture(scope="session")
def camera_fn(tiny):
  return jax.jit(lambda scene, ground, cond, rng: render_camera(scene, ground, cond, rng, tiny.camera))
