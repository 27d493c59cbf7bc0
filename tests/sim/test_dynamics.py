"""The kinematic bicycle against its closed form and an independent fine Euler integration."""

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim import dynamics, get_world_config
from mfjax.sim.dynamics import EgoState

CONFIG = get_world_config("tiny")


def _rollout(ego, action, steps):
  def body(e, _):
    e = dynamics.step_ego(e, action, CONFIG)
    return e, e
  return jax.jit(lambda e: jax.lax.scan(body, e, None, length=steps))(ego)


def _closed_form_speed_distance(v0, throttle, brake, t):
  e = CONFIG.ego
  v_inf = (e.throttle_accel * throttle - e.brake_decel * brake) / e.drag
  v = v_inf + (v0 - v_inf) * np.exp(-e.drag * t)
  s = v_inf * t + (v0 - v_inf) * (1 - np.exp(-e.drag * t)) / e.drag
  return v, s


def test_constant_inputs_follow_the_closed_form_circle():
  steer, throttle = 0.4, 0.5
  ego = EgoState(position=jnp.array([10.0, -5.0]), yaw=jnp.asarray(0.3), speed=jnp.asarray(2.0))
  steps = 200
  _, traj = _rollout(ego, jnp.array([steer, throttle, 0.0]), steps)
  t = CONFIG.dt * np.arange(1, steps + 1)
  v_want, s_want = _closed_form_speed_distance(2.0, throttle, 0.0, t)
  np.testing.assert_allclose(traj.speed, v_want, rtol=1e-4)
  kappa = np.tan(steer * CONFIG.max_steer_rad) / CONFIG.ego.wheelbase_m
  psi = 0.3 + kappa * s_want
  x_want = 10.0 + (np.sin(psi) - np.sin(0.3)) / kappa
  y_want = -5.0 + (np.cos(0.3) - np.cos(psi)) / kappa
  np.testing.assert_allclose(traj.position[:, 0], x_want, atol=2e-3)
  np.testing.assert_allclose(traj.position[:, 1], y_want, atol=2e-3)
  # Steering left (steer > 0) turns counter-clockwise: the yaw grows.
  assert float(traj.yaw[5]) > 0.3


def test_fine_euler_integration_agrees():
  steer, throttle, brake = -0.7, 0.8, 0.1
  ego = EgoState(position=jnp.zeros(2), yaw=jnp.asarray(0.0), speed=jnp.asarray(5.0))
  steps = 60
  final, _ = _rollout(ego, jnp.array([steer, throttle, brake]), steps)
  e = CONFIG.ego
  x, y, psi, v = 0.0, 0.0, 0.0, 5.0
  h = 1e-4
  delta = steer * CONFIG.max_steer_rad
  for _ in range(int(round(steps * CONFIG.dt / h))):
    x += h * v * np.cos(psi)
    y += h * v * np.sin(psi)
    psi += h * v * np.tan(delta) / e.wheelbase_m
    v = max(v + h * (e.throttle_accel * throttle - e.brake_decel * brake - e.drag * v), 0.0)
  np.testing.assert_allclose(final.position, [x, y], atol=5e-3)
  np.testing.assert_allclose(float(final.speed), v, atol=1e-3)
  first, _ = _rollout(ego, jnp.array([steer, throttle, brake]), 1)
  assert float(first.yaw) < 0  # steer < 0 turns right (clockwise)


def test_braking_stops_exactly_and_never_reverses():
  ego = EgoState(position=jnp.zeros(2), yaw=jnp.asarray(0.0), speed=jnp.asarray(10.0))
  _, traj = _rollout(ego, jnp.array([0.0, 0.0, 1.0]), 100)
  speed = np.asarray(traj.speed)
  assert speed.min() == 0.0 and np.all(np.diff(speed) <= 0)
  e = CONFIG.ego
  v_inf = -e.brake_decel / e.drag
  t_stop = np.log((10.0 - v_inf) / -v_inf) / e.drag
  s_stop = v_inf * t_stop + (10.0 - v_inf) * (1 - np.exp(-e.drag * t_stop)) / e.drag
  np.testing.assert_allclose(float(traj.position[-1, 0]), s_stop, rtol=1e-4)
  assert np.all(np.diff(np.asarray(traj.position[:, 0])) >= -1e-6)


def test_inverse_longitudinal_model_round_trips():
  speed = jnp.linspace(0.0, 15.0, 16)
  for accel in (-4.0, 0.0, 1.5):
    throttle, brake = dynamics.controls_for_acceleration(speed, jnp.full_like(speed, accel), CONFIG)
    e = CONFIG.ego
    got = e.throttle_accel * throttle - e.brake_decel * brake - e.drag * speed
    np.testing.assert_allclose(got, accel, atol=1e-5)


def test_actions_are_clipped_and_nan_safe():
  ego = EgoState(position=jnp.zeros(2), yaw=jnp.asarray(0.0), speed=jnp.asarray(3.0))
  a = dynamics.step_ego(ego, jnp.array([5.0, 2.0, -1.0]), CONFIG)
  b = dynamics.step_ego(ego, jnp.array([1.0, 1.0, 0.0]), CONFIG)
  np.testing.assert_allclose(a.position, b.position)
  c = dynamics.step_ego(ego, jnp.array([jnp.nan, jnp.nan, jnp.nan]), CONFIG)
  assert np.all(np.isfinite(c.position))
