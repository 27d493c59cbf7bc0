"""TransFuser's (2022) PID waypoint controller and its agent-side logic, in pure JAX.

The network predicts waypoints w_0 .. w_{T-1}, `waypoint_dt` = 0.5 s apart,
in the vehicle frame (x forward, y left, metres; w_0 is the first point
ahead, not the origin). One processed frame of control (`pid_control`) is:

    desired speed   v* = ||w_0 - w_1|| / waypoint_dt        (= 2 ||w_0 - w_1||)   m/s
                    v* = creep_speed (4 m/s) while creeping (is_stuck)
    brake           b  = v* < brake_speed (0.4)  or  v / v* > brake_ratio (1.1)
                         (written v > brake_ratio v* so that v* = 0 never divides)
    speed error     e_v = clip(v* - v, 0, clip_delta (0.25))
    throttle        u  = clip(PID_speed(e_v), 0, clip_throttle (0.75)),  u = 0 if b
    aim point       a  = (w_0 + w_1) / 2
    angle error     e_s = degrees(atan2(a_y, a_x)) / 90,  e_s = 0 if v < 0.01 or b
    steer           s  = clip(PID_turn(e_s), -1, 1)
    damping         s  = steer_damping (0.5) s  if b or creeping

with each PID over a window W of its last n errors, pre-filled with zeros and
oldest first, updated by pushing the new error (W <- [W_1 .. W_{n-1}, e_t]):

    PID(e_t) = K_P e_t + K_I mean(W) + K_D (e_t - e_{t-1}),

mean(W) taken after the push and e_{t-1} = W_{n-1} before it (0 at the start).
Turn PID: K_P 1.25, K_I 0.75, K_D 0.3, n 20; speed PID: K_P 5.0, K_I 0.5,
K_D 1.0, n 20.

Frame and sign: TransFuser's waypoints have y to the right, so the same
formula gives its steer > 0 to the right; mfjax's frame has y to the LEFT and
steer > 0 turns LEFT, so the formula is used as written with no sign flip: an
aim point with a_y > 0 (on the left) gives e_s > 0 and steers left.

Creep (TransFuser's unstick logic), counted in processed frames: with
`stuck` the number of processed frames at speed < 0.1 m/s and `creep` the
number of creep frames taken,

    is_stuck  = stuck > stuck_threshold (1100 / 2)  and  creep < creep_duration (30 / 2)
    creep    += is_stuck
    stuck    <- stuck + 1          if v < stuck_speed (0.1 m/s)
    stuck, creep <- 0, 0           elif v > stuck_speed and not is_stuck

so after about 55 s (at 20 Hz, action repeat 2) without moving the car
creeps at 4 m/s for 15 processed frames (1.5 s). A caller may pass
`creep_blocked` (TransFuser: LiDAR points in a small box just ahead), which
turns a creep frame into a full brake.

Non-finite inputs: if any waypoint or the speed is not finite, the frame is a
full brake (steer 0, throttle 0, brake 1) and the windows receive the errors
of an all-zero plan (both 0), so neither the controls nor the state ever hold
NaN or inf.

Action repeat (`agent_step`): the simulator runs at 20 Hz and the network acts
every `action_repeat` (2) frames. `ControllerState.frame` counts simulator
frames; on frames with frame % action_repeat == 0 the controller runs
(`pid_control`) and stores its action, on the others it returns the stored
action and leaves PIDs and counters unchanged (TransFuser returns its
previous `carla.VehicleControl`). `acts_this_frame` tells a scan whether the
network needs to run at all on a given frame. `decision_step` is one
network decision of a loop that holds the action itself: `pid_control`,
with the action stored and `frame` advanced by `action_repeat`, the state
`agent_step` reaches over those frames.

Everything is jittable, works under `vmap` over a batch of controllers (all
branches are `jnp.where` selects), and has fixed shapes.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.configs.controller import ControllerConfig


@flax.struct.dataclass
class ControllerState:
  """Everything `pid_control` / `agent_step` carry between frames (add a leading [B] under vmap).

  The previous error of each PID is the newest window entry, `window[-1]`.
  """

  turn_window: jax.Array  # [turn_n] float32, angle errors (units of 90 deg), oldest first
  speed_window: jax.Array  # [speed_n] float32 m/s, clipped speed errors, oldest first
  stuck_counter: jax.Array  # [] int32, processed frames at speed < stuck_speed since last moving
  creep_counter: jax.Array  # [] int32, creep frames taken since last moving
  frame: jax.Array  # [] int32, simulator frames seen by `agent_step`
  last_action: jax.Array  # [3] float32: steer [-1, 1], throttle [0, 1], brake {0, 1}

  @property
  def turn_previous_error(self) -> jax.Array:
    """[] e_{t-1} of the turn PID."""
    return self.turn_window[..., -1]

  @property
  def speed_previous_error(self) -> jax.Array:
    """[] m/s, e_{t-1} of the speed PID."""
    return self.speed_window[..., -1]


def init_controller(config: ControllerConfig) -> ControllerState:
  """A fresh controller: zero-filled windows, zero counters, a full-brake last action."""
  config.validate()
  izero = jnp.zeros((), jnp.int32)
  return ControllerState(
      turn_window=jnp.zeros((config.turn_n,), jnp.float32),
      speed_window=jnp.zeros((config.speed_n,), jnp.float32),
      stuck_counter=izero,
      creep_counter=izero,
      frame=izero,
      last_action=jnp.array([0.0, 0.0, 1.0], jnp.float32),
  )


def pid_step(window: jax.Array, error: jax.Array, kp: float, ki: float, kd: float) -> tuple[jax.Array, jax.Array]:
  """One PID step: push `error` into the window, then KP e + KI mean(W) + KD (e - e_prev).

  Args:
    window: [n] past errors, oldest first (e_prev = window[-1]).
    error: [] the new error e_t.

  Returns:
    (output [], window [n] with e_t appended and the oldest entry dropped).
  """
  previous = window[-1]
  window = jnp.concatenate([window[1:], error[None]])
  return kp * error + ki * jnp.mean(window) + kd * (error - previous), window


def desired_speed(waypoints: jax.Array, config: ControllerConfig) -> jax.Array:
  """[] m/s, ||w_0 - w_1|| / waypoint_dt for waypoints [T, 2] (T >= 2) in metres."""
  return jnp.linalg.norm(waypoints[0] - waypoints[1]) / config.waypoint_dt


def aim_angle(waypoints: jax.Array) -> jax.Array:
  """[] angle error, degrees(atan2(a_y, a_x)) / 90 with a = (w_0 + w_1) / 2; > 0 to the left."""
  aim = 0.5 * (waypoints[0] + waypoints[1])
  return jnp.degrees(jnp.arctan2(aim[1], aim[0])) / 90.0


def pid_control(
    waypoints: jax.Array,
    speed: jax.Array,
    state: ControllerState,
    config: ControllerConfig,
    is_stuck: jax.Array | bool | None = None,
    creep_blocked: jax.Array | bool | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, ControllerState]:
  """One processed frame of TransFuser's controller (equations in the module docstring).

  Args:
    waypoints: [T, 2] m, T >= 2, vehicle frame (x forward, y left), 0.5 s apart.
    speed: [] m/s, the ego's current speed.
    state: the controller state of the previous processed frame.
    config: the constants.
    is_stuck: [] bool or None. None: the creep logic decides from the state's
      counters (TransFuser's agent). A value overrides that decision for this
      frame; the counters then update with it.
    creep_blocked: [] bool or None. If true on a creep frame, brake fully
      instead (TransFuser's LiDAR safety box).

  Returns:
    steer [] in [-1, 1] (> 0 left), throttle [] in [0, clip_throttle],
    brake [] float32 in {0, 1}, and the new state (PID windows and creep
    counters advanced; `frame` and `last_action` are `agent_step`'s and are
    left unchanged).
  """
  if waypoints.ndim != 2 or waypoints.shape[0] < 2 or waypoints.shape[1] != 2:
    raise ValueError(f"pid_control: waypoints must be [T >= 2, 2], got {waypoints.shape}")
  waypoints = jnp.asarray(waypoints, jnp.float32)
  speed = jnp.asarray(speed, jnp.float32)
  # Non-finite inputs: control an all-zero plan at speed 0, then force a full brake.
  speed_ok = jnp.isfinite(speed)
  speed = jnp.where(speed_ok, speed, 0.0)
  waypoints_ok = jnp.all(jnp.isfinite(waypoints))
  waypoints = jnp.where(waypoints_ok, waypoints, 0.0)

  # Creep decision (TransFuser agent), from the counters before this frame.
  if is_stuck is None:
    is_stuck = (state.stuck_counter > config.stuck_threshold) & (state.creep_counter < config.creep_duration)
  else:
    is_stuck = jnp.asarray(is_stuck, bool)
  blocked = jnp.zeros((), bool) if creep_blocked is None else jnp.asarray(creep_blocked, bool)

  target = desired_speed(waypoints, config)
  target = jnp.where(is_stuck, config.creep_speed, target)
  valid = speed_ok & waypoints_ok & jnp.isfinite(target)
  target = jnp.where(valid, target, 0.0)
  brake = (target < config.brake_speed) | (speed > config.brake_ratio * target)

  angle = jnp.where(valid, aim_angle(waypoints), 0.0)
  angle = jnp.where((speed < config.standstill_speed) | brake, 0.0, angle)
  steer, turn_window = pid_step(state.turn_window, angle, config.turn_kp, config.turn_ki, config.turn_kd)
  steer = jnp.clip(steer, -1.0, 1.0)

  delta = jnp.clip(target - speed, 0.0, config.clip_delta)
  throttle, speed_window = pid_step(state.speed_window, delta, config.speed_kp, config.speed_ki, config.speed_kd)
  throttle = jnp.clip(throttle, 0.0, config.clip_throttle)

  brake = brake | (is_stuck & blocked)
  throttle = jnp.where(brake, 0.0, throttle)
  steer = jnp.where(brake | is_stuck, config.steer_damping * steer, steer)
  # Full brake on non-finite inputs.
  steer = jnp.where(valid, steer, 0.0)
  throttle = jnp.where(valid, throttle, 0.0)
  brake = brake | ~valid

  # Creep counters (TransFuser agent, after its control_pid call).
  slow = speed < config.stuck_speed
  moving = (speed > config.stuck_speed) & ~is_stuck
  creep_counter = jnp.where(moving, 0, state.creep_counter + is_stuck.astype(jnp.int32))
  stuck_counter = jnp.where(slow, state.stuck_counter + 1, jnp.where(moving, 0, state.stuck_counter))

  state = state.replace(
      turn_window=turn_window,
      speed_window=speed_window,
      stuck_counter=stuck_counter.astype(jnp.int32),
      creep_counter=creep_counter.astype(jnp.int32),
  )
  return steer, throttle, brake.astype(jnp.float32), state


def acts_this_frame(state: ControllerState, config: ControllerConfig) -> jax.Array:
  """[] bool, whether `agent_step` runs the controller (and needs fresh waypoints) this frame."""
  return state.frame % config.action_repeat == 0


def agent_step(
    waypoints: jax.Array,
    speed: jax.Array,
    state: ControllerState,
    config: ControllerConfig,
    is_stuck: jax.Array | bool | None = None,
    creep_blocked: jax.Array | bool | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, ControllerState]:
  """One simulator frame with action repeat.

  On frames with `frame % action_repeat == 0` this is `pid_control` (and the
  action is stored in `last_action`); on the others the stored action is
  returned, the waypoints are ignored and only `frame` advances. Arguments and
  returns as `pid_control`.
  """
  steer, throttle, brake, new_state = pid_control(waypoints, speed, state, config, is_stuck, creep_blocked)
  act = acts_this_frame(state, config)
  action = jnp.where(act, jnp.stack([steer, throttle, brake]), state.last_action)
  new_state = jax.tree.map(lambda new, old: jnp.where(act, new, old), new_state, state)
  new_state = new_state.replace(frame=state.frame + 1, last_action=action)
  return action[0], action[1], action[2], new_state


def decision_step(
    waypoints: jax.Array,
    speed: jax.Array,
    state: ControllerState,
    config: ControllerConfig,
    is_stuck: jax.Array | bool | None = None,
    creep_blocked: jax.Array | bool | None = None,
) -> tuple[jax.Array, ControllerState]:
  """One network decision, its action held for `action_repeat` simulator frames by the caller.

  `pid_control` on fresh waypoints; the action is stored in `last_action`
  and `frame` advances by `action_repeat`: the controls and state of
  `agent_step` on an acting frame followed by its `action_repeat - 1`
  repeating frames. Arguments as `pid_control`.

  Returns:
    (action [3]: steer [-1, 1] (> 0 left), throttle [0, clip_throttle], brake {0, 1}; the new state).
  """
  steer, throttle, brake, new_state = pid_control(waypoints, speed, state, config, is_stuck, creep_blocked)
  action = jnp.stack([steer, throttle, brake])
  return action, new_state.replace(frame=state.frame + config.action_repeat, last_action=action)
