"""TransFuser's PID controller: hand-computed cases, a plain numpy reference, creep, NaN safety, jit + vmap."""

import collections
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.control import (ControllerConfig, ControllerConfigError, agent_step, decision_step, init_controller,
                           pid_control)

CONFIG = ControllerConfig()
TURN = (1.25, 0.75, 0.3)  # KP, KI, KD
SPEED = (5.0, 0.5, 1.0)


def pid(e, window, gains):
  """Hand formula for one step: window = errors after the push, zero-prefilled to n = 20."""
  kp, ki, kd = gains
  padded = [0.0] * (20 - len(window)) + list(window)
  return kp * e + ki * sum(padded) / 20 + kd * (e - padded[-2])


class ReferencePID:
  """TransFuser's PIDController: a deque of n zeros, mean of the window, difference of its last two entries."""

  def __init__(self, kp, ki, kd, n=20):
    self.gains, self.window = (kp, ki, kd), collections.deque([0.0] * n, maxlen=n)

  def step(self, error):
    self.window.append(error)
    kp, ki, kd = self.gains
    return kp * error + ki * np.mean(self.window) + kd * (self.window[-1] - self.window[-2])


class ReferenceAgent:
  """TransFuser's control_pid and agent creep / damping logic in float64 numpy, mfjax frame (y left)."""

  def __init__(self):
    self.turn, self.speed = ReferencePID(*TURN), ReferencePID(*SPEED)
    self.stuck, self.creep = 0, 0

  def step(self, wp, v):
    is_stuck = self.stuck > 1100 / 2 and self.creep < 30 / 2
    if is_stuck:
      self.creep += 1
    desired = np.linalg.norm(wp[0] - wp[1]) * 2.0
    if is_stuck:
      desired = 4.0
    brake = desired < 0.4 or (v / desired) > 1.1
    aim = (wp[0] + wp[1]) / 2.0
    angle = np.degrees(np.arctan2(aim[1], aim[0])) / 90
    if v < 0.01 or brake:
      angle = 0.0
    steer = np.clip(self.turn.step(angle), -1.0, 1.0)
    throttle = np.clip(self.speed.step(np.clip(desired - v, 0.0, 0.25)), 0.0, 0.75)
    throttle = 0.0 if brake else throttle
    if brake or is_stuck:
      steer *= 0.5
    if v < 0.1:
      self.stuck += 1
    elif v > 0.1 and not is_stuck:
      self.stuck, self.creep = 0, 0
    return np.array([steer, throttle, float(brake)])


def control(wp, v, state, **kw):
  steer, throttle, brake, state = pid_control(jnp.asarray(wp, jnp.float32), v, state, CONFIG, **kw)
  return float(steer), float(throttle), float(brake), state


def test_desired_speed_and_brake_rule():
  # ||w0 - w1|| = 2.5 m over 0.5 s: desired 5 m/s.
  wp = np.array([[3.0, 0.0], [4.5, 2.0], [6.0, 4.0], [7.5, 6.0]])
  _, throttle, brake, _ = control(wp, 4.9, init_controller(CONFIG))
  assert brake == 0.0
  delta = 0.1  # clip(5 - 4.9, 0, 0.25)
  assert throttle == pytest.approx(pid(delta, [delta], SPEED), rel=1e-5)  # 0.6025
  assert control(wp, 5.4, init_controller(CONFIG))[2] == 0.0  # 5.4 / 5 = 1.08 <= 1.1
  assert control(wp, 5.6, init_controller(CONFIG))[2] == 1.0  # 1.12 > 1.1
  # Desired speed 2 * 0.19 = 0.38 < 0.4 m/s: brake even at standstill, throttle 0.
  slow = np.array([[1.0, 0.0], [1.19, 0.0], [1.38, 0.0], [1.57, 0.0]])
  _, throttle, brake, _ = control(slow, 0.0, init_controller(CONFIG))
  assert (throttle, brake) == (0.0, 1.0)
  # Throttle clip: a large speed error saturates delta at 0.25 and throttle at 0.75.
  _, throttle, _, state = control(wp, 0.0, init_controller(CONFIG))
  assert throttle == 0.75 and float(state.speed_window[-1]) == 0.25


def test_aim_angle_and_steer_sign_y_left():
  # Aim (w0 + w1) / 2 = (2, 2): 45 degrees to the LEFT, angle error 0.5, steer > 0 (left).
  wp = np.array([[1.0, 1.0], [3.0, 3.0], [5.0, 5.0], [7.0, 7.0]])
  steer, _, brake, state = control(wp, 4.0, init_controller(CONFIG))
  assert brake == 0.0
  assert float(state.turn_window[-1]) == pytest.approx(0.5, rel=1e-6)
  assert steer == pytest.approx(pid(0.5, [0.5], TURN), rel=1e-5) and steer > 0  # 0.79375
  mirrored = wp * np.array([1.0, -1.0])
  steer_right, _, _, _ = control(mirrored, 4.0, init_controller(CONFIG))
  assert steer_right == pytest.approx(-steer, rel=1e-6)
  # Steer clip at +-1: aim almost straight left (angle ~ 1) after windup.
  state = init_controller(CONFIG)
  for _ in range(5):
    steer, _, _, state = control(np.array([[0.01, 2.0], [0.01, 4.0], [0, 6], [0, 8]]), 2.0, state)
  assert steer == 1.0


def test_angle_is_zero_at_standstill_and_when_braking():
  wp = np.array([[1.0, 1.0], [3.0, 3.0], [5.0, 5.0], [7.0, 7.0]])
  steer, _, brake, state = control(wp, 0.005, init_controller(CONFIG))
  assert brake == 0.0 and steer == 0.0 and float(state.turn_window[-1]) == 0.0
  # Braking (speed 7 > 1.1 * 5.66): angle 0 pushed, and the integral / derivative of the
  # previous error remain, damped by 0.5.
  steer, _, _, state = control(wp, 4.0, init_controller(CONFIG))
  steer, throttle, brake, state = control(wp, 7.0, state)
  assert (throttle, brake) == (0.0, 1.0)
  assert float(state.turn_window[-1]) == 0.0
  assert steer == pytest.approx(0.5 * pid(0.0, [0.5, 0.0], TURN), rel=1e-5)  # 0.5 * (0.01875 - 0.15)


def test_windows_integral_and_derivative_over_several_steps():
  # Aim angles 1/6, -1/3, 1/2 (15, -30, 45 degrees), speed 4 m/s, desired 4 + 0.05 k m/s (throttle below its clip).
  state = init_controller(CONFIG)
  angles, deltas = [], []
  for k, degrees in enumerate([15.0, -30.0, 45.0]):
    r = 0.5 * (4.0 + 0.05 * k)  # ||w0 - w1||
    direction = np.array([math.cos(math.radians(degrees)), math.sin(math.radians(degrees))])
    wp = np.stack([2.0 * direction, (2.0 + r) * direction, (2.0 + 2 * r) * direction, (2.0 + 3 * r) * direction])
    steer, throttle, brake, state = control(wp, 4.0, state)
    angles.append(degrees / 90.0)
    deltas.append(0.05 * k)
    assert brake == 0.0
    assert steer == pytest.approx(pid(angles[-1], angles, TURN), rel=1e-5, abs=1e-6)
    assert throttle == pytest.approx(pid(deltas[-1], deltas, SPEED), rel=1e-5, abs=1e-6)
  np.testing.assert_allclose(state.turn_window, [0.0] * 17 + angles, rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(state.speed_window, [0.0] * 17 + deltas, rtol=1e-5, atol=1e-6)
  assert float(state.turn_previous_error) == pytest.approx(0.5, rel=1e-6)
  # KI term alone: the mean runs over all 20 entries, zeros included (not over the 3 pushed).
  ki_term = 0.75 * sum(angles) / 20
  kd_term = 0.3 * (angles[2] - angles[1])
  assert float(steer) == pytest.approx(1.25 * angles[2] + ki_term + kd_term, rel=1e-5)


def test_window_drops_the_oldest_error_after_n_steps():
  state = init_controller(CONFIG)
  wp = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])  # desired 4 m/s
  speeds = np.linspace(3.0, 3.95, 25)
  for v in speeds:
    _, _, _, state = control(wp, float(v), state)
  np.testing.assert_allclose(state.speed_window, np.clip(4.0 - speeds[-20:], 0, 0.25), rtol=1e-5)


def _scan(waypoints_TxWx2, speeds_T, config=CONFIG):
  """Processed frames in one jitted scan; returns actions [T, 3] and the final state."""

  def body(state, inputs):
    wp, v = inputs
    steer, throttle, brake, state = pid_control(wp, v, state, config)
    return state, (jnp.stack([steer, throttle, brake]), state.stuck_counter, state.creep_counter)

  run = jax.jit(lambda w, s: jax.lax.scan(body, init_controller(config), (w, s)))
  state, (actions, stuck, creep) = run(jnp.asarray(waypoints_TxWx2, jnp.float32), jnp.asarray(speeds_T, jnp.float32))
  return np.asarray(actions), np.asarray(stuck), np.asarray(creep), state


def test_creep_triggers_after_threshold_and_lasts_its_duration():
  frames = 600
  # A plan that says stop (w0 = w1, desired 0), slightly to the left, at 0.05 m/s: stuck,
  # yet above the 0.01 m/s standstill speed so the angle error is live while creeping.
  wp = np.tile(np.array([[2.0, 0.5], [2.0, 0.5], [2.0, 0.5], [2.0, 0.5]]), (frames, 1, 1))
  speeds = np.full(frames, 0.05)
  actions, stuck, creep, final = _scan(wp, speeds)
  creeping = actions[:, 1] > 0
  # Frame k sees stuck counter k; creep when k > 550, for 15 frames.
  expected = (np.arange(frames) > 550) & (np.arange(frames) <= 550 + 15)
  np.testing.assert_array_equal(creeping, expected)
  np.testing.assert_array_equal(actions[:, 2], (~expected).astype(np.float32))
  np.testing.assert_array_equal(stuck, np.arange(1, frames + 1))
  assert creep[-1] == 15
  # Steer damping while creeping and braking, against the numpy reference.
  reference = ReferenceAgent()
  expected_actions = np.stack([reference.step(w, v) for w, v in zip(wp.astype(np.float64), speeds)])
  np.testing.assert_allclose(actions, expected_actions, rtol=1e-4, atol=1e-6)
  assert np.all(actions[expected, 0] > 0)  # steering left while creeping
  # Moving (not creeping) resets both counters; creep can then trigger again.
  assert int(final.stuck_counter) == frames and int(final.creep_counter) == 15
  _, _, _, state = control(wp[0], 2.0, final)
  assert int(state.stuck_counter) == 0 and int(state.creep_counter) == 0


def test_steer_damping_factor():
  wp = np.array([[1.0, 1.0], [3.0, 3.0], [5.0, 5.0], [7.0, 7.0]])
  free, _, _, _ = control(wp, 3.0, init_controller(CONFIG))
  forced, throttle, brake, state = control(wp, 3.0, init_controller(CONFIG), is_stuck=True)  # desired 4 m/s
  assert brake == 0.0 and throttle > 0.0
  assert forced == pytest.approx(0.5 * free, rel=1e-6)
  assert int(state.creep_counter) == 1
  # Creep blocked by the safety box: full brake, no throttle.
  _, throttle, brake, _ = control(wp, 0.0, init_controller(CONFIG), is_stuck=True, creep_blocked=True)
  assert (throttle, brake) == (0.0, 1.0)


@pytest.mark.parametrize("case", ["nan_unused_waypoint", "inf_waypoint", "all_nan", "nan_speed", "inf_speed"])
def test_non_finite_inputs_give_full_brake_and_a_finite_state(case):
  wp = np.array([[1.0, 1.0], [3.0, 3.0], [5.0, 5.0], [7.0, 7.0]], np.float32)
  speed = 3.0
  if case == "nan_unused_waypoint":
    wp[3, 0] = np.nan
  elif case == "inf_waypoint":
    wp[0, 1] = np.inf
  elif case == "all_nan":
    wp[:] = np.nan
  else:
    speed = np.nan if case == "nan_speed" else np.inf
  state = init_controller(CONFIG)
  _, _, _, state = control(np.array([[1.0, 1.0], [3.0, 3.0], [5, 5], [7, 7]]), 3.0, state)  # nonzero history
  steer, throttle, brake, state = control(wp, speed, state)
  assert (steer, throttle, brake) == (0.0, 0.0, 1.0)
  for leaf in jax.tree.leaves(state):
    assert np.all(np.isfinite(leaf))
  steer, throttle, brake, state = control(np.array([[1.0, 1.0], [3.0, 3.0], [5, 5], [7, 7]]), 3.0, state)
  assert all(np.isfinite([steer, throttle, brake]))


def test_jit_vmap_over_a_batch_matches_the_reference():
  rng = np.random.default_rng(0)
  batch, frames = 8, 12
  forward = rng.uniform(0.0, 3.0, (frames, batch, 1, 1)) * np.array([1.0, 0.0])
  steps = forward + rng.normal(0, 0.4, (frames, batch, 1, 2))
  wp = np.cumsum(np.broadcast_to(steps, (frames, batch, 4, 2)), axis=2)  # [T, B, 4, 2]
  speeds = rng.uniform(0.0, 6.0, (frames, batch))
  speeds[:, 0] = 0.0  # one controller at a standstill
  step = jax.jit(jax.vmap(lambda w, v, s: pid_control(w, v, s, CONFIG)))
  state = jax.vmap(lambda _: init_controller(CONFIG))(jnp.arange(batch))
  references = [ReferenceAgent() for _ in range(batch)]
  for t in range(frames):
    steer, throttle, brake, state = step(jnp.asarray(wp[t], jnp.float32), jnp.asarray(speeds[t], jnp.float32), state)
    assert steer.shape == (batch,) and state.turn_window.shape == (batch, 20)
    expected = np.stack([references[b].step(wp[t, b], speeds[t, b]) for b in range(batch)])
    np.testing.assert_allclose(np.stack([steer, throttle, brake], -1), expected, rtol=1e-4, atol=1e-5)
  assert step._cache_size() == 1  # no recompilation across frames


def test_agent_step_repeats_the_action_on_odd_frames():
  wp = jnp.array([[1.0, 1.0], [3.0, 3.0], [5.0, 5.0], [7.0, 7.0]])
  step = jax.jit(lambda w, v, s: agent_step(w, v, s, CONFIG))
  state = init_controller(CONFIG)
  steer0, throttle0, brake0, state = step(wp, 4.0, state)
  processed = state
  # Frame 1: new (even non-finite) waypoints are ignored, the action and PID state are kept.
  steer1, throttle1, brake1, state = step(wp * jnp.nan, 1.0, state)
  assert (float(steer1), float(throttle1), float(brake1)) == (float(steer0), float(throttle0), float(brake0))
  np.testing.assert_array_equal(state.turn_window, processed.turn_window)
  assert int(state.frame) == 2
  # Frame 2 runs the controller again: the window advances.
  _, _, _, state = step(wp, 4.0, state)
  np.testing.assert_allclose(state.turn_window[-2:], [0.5, 0.5], rtol=1e-6)


def test_decision_step_is_agent_step_over_its_repeated_frames():
  wp = jnp.array([[1.0, 0.5], [3.0, 1.0], [5.0, 1.5], [7.0, 2.0]])
  decide = jax.jit(lambda w, v, s: decision_step(w, v, s, CONFIG))
  step = jax.jit(lambda w, v, s: agent_step(w, v, s, CONFIG))
  state = init_controller(CONFIG)
  decided = state
  for speed in (0.0, 2.0, 4.5):
    action, decided = decide(wp, speed, decided)
    for _ in range(CONFIG.action_repeat):
      steer, throttle, brake, state = step(wp, speed, state)
      np.testing.assert_array_equal(action, [steer, throttle, brake])
    for a, b in zip(jax.tree.leaves(decided), jax.tree.leaves(state)):
      np.testing.assert_array_equal(a, b)


def test_config_validate():
  CONFIG.validate()
  with pytest.raises(ControllerConfigError, match="waypoint_dt"):
    ControllerConfig(waypoint_dt=0.0).validate()
  with pytest.raises(ControllerConfigError, match="action_repeat"):
    init_controller(ControllerConfig(action_repeat=0))
