"""Route following: TransFuser's RoutePlanner against a plain-Python deque reference, monotone progress."""

from collections import deque
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim import routes


class ReferencePlanner:
  """TransFuser 2022 RoutePlanner.run_step (min_distance, max_distance), on plain points."""

  def __init__(self, points, min_distance=7.5, max_distance=50.0):
    self.route = deque(np.asarray(points, float))
    self.min_distance, self.max_distance = min_distance, max_distance

  def run_step(self, gps):
    if len(self.route) == 1:
      return self.route[0]
    to_pop, farthest, cumulative = 0, -np.inf, 0.0
    for i in range(1, len(self.route)):
      if cumulative > self.max_distance:
        break
      cumulative += np.linalg.norm(self.route[i] - self.route[i - 1])
      distance = np.linalg.norm(self.route[i] - gps)
      if distance <= self.min_distance and distance > farthest:
        farthest, to_pop = distance, i
    for _ in range(to_pop):
      if len(self.route) > 2:
        self.route.popleft()
    return self.route[1]


def test_route_planner_matches_the_reference():
  rng = np.random.default_rng(0)
  # A wiggly path with irregular sparse spacing (2 to 20 m), driven with lateral noise.
  steps = rng.uniform(2.0, 20.0, 40)
  angles = np.cumsum(rng.normal(0, 0.3, 40))
  sparse = np.cumsum(np.stack([steps * np.cos(angles), steps * np.sin(angles)], 1), 0)
  sparse = np.concatenate([np.zeros((1, 2)), sparse]).astype(np.float32)
  towns = SimpleNamespace(routes=SimpleNamespace(sparse_points=jnp.asarray(sparse)[None, None],
                                                 num_sparse=jnp.asarray([[len(sparse)]], jnp.int32),
                                                 sparse_command=jnp.zeros((1, 1, len(sparse)), jnp.int32)))
  dense = np.concatenate([np.linspace(sparse[i], sparse[i + 1], 10, endpoint=False) for i in range(len(sparse) - 1)])
  positions = dense + rng.normal(0, 1.0, dense.shape)
  plan = jax.jit(lambda index, position: routes.plan_target(towns, 0, 0, index, position, 7.5, 50.0))
  reference = ReferencePlanner(sparse)
  index = jnp.int32(0)
  for position in positions.astype(np.float32):
    index, target, _ = plan(index, jnp.asarray(position))
    np.testing.assert_allclose(np.asarray(target), reference.run_step(position), atol=1e-5)


def test_progress_never_decreases_and_tracks_the_route(env):
  k, r = jnp.int32(0), jnp.int32(0)
  points = np.asarray(env.towns.routes.points[0, 0, : int(env.towns.routes.num_points[0, 0])])
  update = jax.jit(lambda index, position: routes.update_progress(env.towns, k, r, index, position))
  index = jnp.int32(0)
  rng = np.random.default_rng(1)
  for i in range(0, len(points) - 1, 3):
    offset = rng.normal(0, 0.5, 2).astype(np.float32)
    new_index, distance, _ = update(index, jnp.asarray(points[i] + offset))
    assert int(new_index) >= int(index)
    assert abs(int(new_index) - i) <= 2 and float(distance) <= np.linalg.norm(offset) + 1e-4
    index = new_index
    if i == 3 * (len(points) // 6):  # halfway: driving back 20 m does not undo progress
      back, distance, _ = update(index, jnp.asarray(points[i - 20]))
      assert int(back) == int(index) and float(distance) > 10.0
