"""mfjax.eval: closed-loop scoring (CARLA leaderboard 1.0 formulas as LongSet6 uses them)."""

from mfjax.eval.metrics import INFRACTION_NAMES, LEADERBOARD_PENALTIES, PENALTIES, aggregate, route_score

__all__ = ["INFRACTION_NAMES", "LEADERBOARD_PENALTIES", "PENALTIES", "aggregate", "route_score"]
