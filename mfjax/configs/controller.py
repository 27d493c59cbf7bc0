"""`ControllerConfig`: the constants of TransFuser's (2022) PID waypoint controller (`mfjax.control.pid`), as data.

It is the `controller` section of the run config (`Config.controller`): the
PID that turns a model's waypoints into steer / throttle / brake when the
model drives (DAgger rollouts in training, closed-loop evaluation), so a
dotted override reaches it (`controller.turn_kp=1.0`). Standard library
only, so configs import without jax.
"""

from __future__ import annotations

import dataclasses

from mfjax.exceptions import ControllerConfigError


def _check(condition: bool, message: str) -> None:
  if not condition:
    raise ControllerConfigError(message)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
  """TransFuser 2022 controller constants (its `config.py` and `control_pid`).

  Hashable, so it can be a static argument of `jax.jit`.
  """

  # Lateral PID on the angle error (units of 90 degrees).
  turn_kp: float = 1.25
  turn_ki: float = 0.75
  turn_kd: float = 0.3
  turn_n: int = 20  # processed frames in the integral window
  # Longitudinal PID on the clipped speed error (m/s).
  speed_kp: float = 5.0
  speed_ki: float = 0.5
  speed_kd: float = 1.0
  speed_n: int = 20  # processed frames in the integral window
  waypoint_dt: float = 0.5  # s between consecutive waypoints
  brake_speed: float = 0.4  # m/s, brake when the desired speed is below this
  brake_ratio: float = 1.1  # brake when speed / desired speed exceeds this
  clip_delta: float = 0.25  # m/s, the speed error is clipped to [0, clip_delta]
  clip_throttle: float = 0.75  # throttle is clipped to [0, clip_throttle]
  standstill_speed: float = 0.01  # m/s, below it the angle error is 0 (no integral wind-up)
  # Agent wrapper: creep out of a standstill, steer damping, action repeat.
  stuck_speed: float = 0.1  # m/s, a processed frame below it counts as stuck
  stuck_threshold: int = 1100 // 2  # processed frames stuck before creeping
  creep_duration: int = 30 // 2  # processed frames of creep
  creep_speed: float = 4.0  # m/s, desired speed while creeping (TransFuser default_speed)
  steer_damping: float = 0.5  # steer factor when braking or creeping
  action_repeat: int = 2  # simulator frames per network / controller step

  def validate(self) -> None:
    _check(self.turn_n >= 1 and self.speed_n >= 1,
           f"controller: turn_n/speed_n must be >= 1, got {self.turn_n}/{self.speed_n}")
    _check(self.waypoint_dt > 0, f"controller.waypoint_dt must be > 0 s, got {self.waypoint_dt}")
    _check(self.brake_speed >= 0, f"controller.brake_speed must be >= 0 m/s, got {self.brake_speed}")
    _check(self.brake_ratio > 0, f"controller.brake_ratio must be > 0, got {self.brake_ratio}")
    _check(self.clip_delta >= 0, f"controller.clip_delta must be >= 0 m/s, got {self.clip_delta}")
    _check(0 <= self.clip_throttle <= 1, f"controller.clip_throttle must be in [0, 1], got {self.clip_throttle}")
    _check(self.stuck_threshold >= 0 and self.creep_duration >= 0,
           f"controller: stuck_threshold/creep_duration must be >= 0, got {self.stuck_threshold}/{self.creep_duration}")
    _check(self.creep_speed > 0, f"controller.creep_speed must be > 0 m/s, got {self.creep_speed}")
    _check(0 <= self.steer_damping <= 1, f"controller.steer_damping must be in [0, 1], got {self.steer_damping}")
    _check(self.action_repeat >= 1, f"controller.action_repeat must be >= 1, got {self.action_repeat}")
