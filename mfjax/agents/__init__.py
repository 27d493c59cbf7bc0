"""mfjax.agents: the agent interface of every rollout, and the network driving its waypoints through the PID.

See core.py for the interface (`init` / `act`); driver.py is the one
implementation of "network -> waypoints -> TransFuser's PID" that in-loop
training's behaviour policy (`mfjax.train.behaviour`) and the closed-loop
model agent (`mfjax.eval.agents.ModelAgent`) share.
"""

from mfjax.agents.core import Agent
from mfjax.agents.driver import ModelDriver

__all__ = ["Agent", "ModelDriver"]
