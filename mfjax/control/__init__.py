"""mfjax.control: TransFuser's (2022) PID waypoint controller, pure JAX (see pid.py for the equations)."""

from mfjax.configs.controller import ControllerConfig
from mfjax.control.pid import (
    ControllerState,
    acts_this_frame,
    agent_step,
    aim_angle,
    decision_step,
    desired_speed,
    init_controller,
    pid_control,
    pid_step,
)
from mfjax.exceptions import ControllerConfigError

__all__ = [
    "ControllerConfig", "ControllerConfigError", "ControllerState", "acts_this_frame", "agent_step", "aim_angle",
    "decision_step", "desired_speed", "init_controller", "pid_control", "pid_step",
]
