"""mfjax.eval: closed-loop scoring (CARLA leaderboard 1.0 formulas as LongSet6 uses them), suites, agents, the loop;
the open-loop proxy on a fixed held-out frame set."""

from mfjax.eval.metrics import INFRACTION_NAMES, LEADERBOARD_PENALTIES, PENALTIES, aggregate, route_score

__all__ = ["INFRACTION_NAMES", "LEADERBOARD_PENALTIES", "PENALTIES", "aggregate", "route_score"]

from mfjax.eval.suites import LONGSET6, LONGSET6_FULL, SMOKE, SUITES, RouteSpec, Suite, get_suite  # noqa: E402
from mfjax.exceptions import SuiteError  # noqa: E402
from mfjax.eval.agents import (  # noqa: E402
    ExpertAgent, ModelAgent, ModelAgentState, ScriptedAgent, ScriptedPlan, model_agent)
from mfjax.eval.closed_loop import STATUS_NAMES, evaluate  # noqa: E402
from mfjax.eval.open_loop import OpenLoopFrames, build_frame_set, open_loop_metrics  # noqa: E402

__all__ += ["LONGSET6", "LONGSET6_FULL", "SMOKE", "SUITES", "RouteSpec", "Suite", "SuiteError", "get_suite",
            "ExpertAgent", "ModelAgent", "ModelAgentState", "ScriptedAgent", "ScriptedPlan", "model_agent",
            "STATUS_NAMES", "evaluate", "OpenLoopFrames", "build_frame_set", "open_loop_metrics"]
