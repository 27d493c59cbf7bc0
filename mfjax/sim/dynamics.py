"""The ego car: a kinematic bicycle with a first-order longitudinal model.

State (world frame): rear-axle position (x, y) m, yaw psi rad, speed v >= 0 m/s.
Control: steer in [-1, 1] (> 0 turns left), throttle in [0, 1], brake in [0, 1].

Lateral (kinematic bicycle about the rear axle, wheelbase L, front-wheel
angle delta = steer * delta_max):

    dx/dt = v cos psi,  dy/dt = v sin psi,  dpsi/dt = v tan(delta) / L.

With delta constant the path is a circle of radius L / tan(delta) whatever
the speed profile, so over one step of arc length ds the update is exact:

    dpsi = ds tan(delta) / L,
    x' = x + (sin(psi + dpsi) - sin psi) / kappa,   kappa = tan(delta) / L,
    y' = y + (cos psi - cos(psi + dpsi)) / kappa,
  (and x' = x + ds cos psi, y' = y + ds sin psi when kappa -> 0).

Longitudinal, with A = throttle_accel, B = brake_decel, k = drag:

    dv/dt = A throttle - B brake - k v  =  k (v_inf - v),   v_inf = (A throttle - B brake) / k,

and v is held at 0 once it reaches 0 (no reverse). For inputs constant over
a step of length dt the solution is exact:

    v(t) = v_inf + (v0 - v_inf) e^{-k t},
    s(t) = v_inf t + (v0 - v_inf) (1 - e^{-k t}) / k,

until v hits 0 at t* = ln((v0 - v_inf) / -v_inf) / k (only when v_inf < 0),
after which v = 0 and s = s(t*). Composing steps therefore reproduces the
closed form for constant inputs exactly (up to float rounding), which the
tests check.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.configs.world import WorldConfig
from mfjax.sim.geometry import wrap_angle


@flax.struct.dataclass
class EgoState:
  """The ego car's kinematic state."""

  position: jax.Array  # [2] m, rear-axle centre, world frame
  yaw: jax.Array  # [] rad, heading of the car's x axis
  speed: jax.Array  # [] m/s, >= 0

  def box_center(self, config: WorldConfig) -> jax.Array:
    """[2] m, centre of the bounding box, `rear_axle_to_center_m` ahead of the rear axle."""
    d = config.ego.rear_axle_to_center_m
    return self.position + d * jnp.stack([jnp.cos(self.yaw), jnp.sin(self.yaw)], -1)


def ego_half_extent(config: WorldConfig) -> jax.Array:
  """[2] m, half length and half width of the ego's box."""
  return jnp.array([0.5 * config.ego.length_m, 0.5 * config.ego.width_m])


def longitudinal(speed: jax.Array, throttle: jax.Array, brake: jax.Array, dt: jax.Array, config: WorldConfig):
  """Exact speed and distance after `dt` s of constant throttle and brake.

  Args:
    speed: [...] m/s, >= 0. throttle, brake: [...] in [0, 1]. dt: [...] s.

  Returns:
    (speed [...] m/s >= 0, distance [...] m >= 0 travelled during dt).
  """
  k = config.ego.drag
  v_inf = (config.ego.throttle_accel * throttle - config.ego.brake_decel * brake) / k
  decay = jnp.exp(-k * dt)
  v_free = v_inf + (speed - v_inf) * decay
  s_free = v_inf * dt + (speed - v_inf) * (1.0 - decay) / k
  # Stop time when the speed would cross zero (v_inf < 0 only).
  ratio = jnp.where(v_inf < 0, (speed - v_inf) / jnp.maximum(-v_inf, 1e-9), 1.0)
  t_stop = jnp.log(jnp.maximum(ratio, 1.0)) / k
  s_stop = v_inf * t_stop + (speed - v_inf) * (1.0 - jnp.exp(-k * t_stop)) / k
  stops = (v_inf < 0) & (v_free <= 0)
  return jnp.where(stops, 0.0, v_free), jnp.maximum(jnp.where(stops, s_stop, s_free), 0.0)


def arc_pose(position: jax.Array, yaw: jax.Array, distance: jax.Array, curvature: jax.Array):
  """Pose after driving `distance` m on a circle of signed `curvature` 1/m (> 0 left).

  Args:
    position: [..., 2] m. yaw, distance, curvature: [...].

  Returns:
    (position [..., 2], yaw [...]).
  """
  dpsi = distance * curvature
  small = jnp.abs(dpsi) < 1e-6
  safe_k = jnp.where(small, 1.0, curvature)
  dx_arc = (jnp.sin(yaw + dpsi) - jnp.sin(yaw)) / safe_k
  dy_arc = (jnp.cos(yaw) - jnp.cos(yaw + dpsi)) / safe_k
  # Second-order series for the straight limit.
  dx_line = distance * (jnp.cos(yaw) - 0.5 * dpsi * jnp.sin(yaw))
  dy_line = distance * (jnp.sin(yaw) + 0.5 * dpsi * jnp.cos(yaw))
  dx = jnp.where(small, dx_line, dx_arc)
  dy = jnp.where(small, dy_line, dy_arc)
  return position + jnp.stack([dx, dy], -1), yaw + dpsi


def clip_action(action: jax.Array) -> jax.Array:
  """[..., 3] (steer, throttle, brake) clipped to [-1, 1] x [0, 1] x [0, 1]; NaN becomes 0."""
  action = jnp.nan_to_num(action)
  return jnp.stack([jnp.clip(action[..., 0], -1.0, 1.0), jnp.clip(action[..., 1], 0.0, 1.0),
                    jnp.clip(action[..., 2], 0.0, 1.0)], -1)


def step_ego(ego: EgoState, action: jax.Array, config: WorldConfig, dt: float | None = None) -> EgoState:
  """One exact step of the bicycle for `action` [3] = (steer, throttle, brake) held for dt s."""
  dt = config.dt if dt is None else dt
  action = clip_action(action)
  curvature = jnp.tan(action[0] * config.max_steer_rad) / config.ego.wheelbase_m
  speed, distance = longitudinal(ego.speed, action[1], action[2], jnp.asarray(dt, jnp.float32), config)
  position, yaw = arc_pose(ego.position, ego.yaw, distance, curvature)
  return EgoState(position=position, yaw=wrap_angle(yaw), speed=speed)


def controls_for_acceleration(speed: jax.Array, accel: jax.Array, config: WorldConfig) -> tuple[jax.Array, jax.Array]:
  """Inverse of the longitudinal model: (throttle, brake) giving dv/dt = accel at `speed`.

  throttle = (accel + k v) / A when that is >= 0, else brake = -(accel + k v) / B;
  both clipped to [0, 1].
  """
  force = accel + config.ego.drag * speed
  throttle = jnp.clip(force / config.ego.throttle_accel, 0.0, 1.0)
  brake = jnp.clip(-force / config.ego.brake_decel, 0.0, 1.0)
  return throttle, brake
