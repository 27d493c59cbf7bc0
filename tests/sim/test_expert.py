"""The privileged expert: drives whole routes, stops for red lights, and labels consistent waypoints."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.evaluate_expert import expert_suite, summarise
from mfjax.eval import ExpertAgent, evaluate
from test_infractions import _approach_red_light


@pytest.mark.slow
def test_expert_completes_the_tiny_held_out_routes():
  result = evaluate(ExpertAgent(), expert_suite(routes=4), world="tiny")
  summary, results = summarise(result), result["routes"]
  assert summary["routes"] == 4 and summary["mean_length_m"] > 300
  assert summary["distance_completion"] >= 95.0, results
  assert summary["collision_free_fraction"] >= 0.75, results
  assert summary["red_lights"] == 0, results


def test_expert_stops_at_a_red_light_and_its_waypoints_collapse(env, jit_reset_to, run_env):
  state, _ = _approach_red_light(env, jit_reset_to, distance_m=25.0, speed=8.0)
  final, (metrics, worlds, waypoints) = jax.tree.map(np.asarray, run_env(state, jnp.zeros(3, jnp.float32), jnp.asarray(True)))
  speed = worlds.ego.speed
  assert metrics["red_light"].sum() == 0
  assert speed[-1] == 0.0 and speed[:20].min() > 2.0  # it brakes smoothly, not at once
  # Stopped: the planned waypoints stay at the car (TransFuser's controller reads that as brake).
  assert np.linalg.norm(waypoints[-1, 1] - waypoints[-1, 0]) < 0.2
  # While driving at v, the waypoints advance about v * 0.5 s each, straight ahead.
  moving = waypoints[0]
  gaps = np.linalg.norm(np.diff(moving, axis=0), axis=1)
  assert np.all(moving[:, 0] > 0) and np.all(gaps > 1.0) and np.all(np.abs(moving[:, 1]) < 1.0)
