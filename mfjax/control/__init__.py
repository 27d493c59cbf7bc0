"""mfjax.control: TransFuser's (2022) PID waypoint controller, pure JAX (see pid.py for the equations)."""

from mfjax.control.pid import (
    ControllerConfig,
    ControllerConfigError,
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

__all__ = [
    "ControllerConfig", "ControllerConfigError", "ControllerState", "acts_this_frame", "agent_step", "aim_angle",
    "decision_step", "desired_speed", "init_controller", "pid_control", "pid_step",
]
