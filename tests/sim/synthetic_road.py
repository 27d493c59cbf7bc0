"""A hand-built straight road as a one-town `Town`-like namespace, for rule tests with known geometry.

Lanes (width 3.5 m), every polyline 21 points:
  0: road, eastbound, y = 0, x 0 -> 200;      1: road, westbound, y = 3.5, x 200 -> 0;
  2: junction connector, eastbound, y = 0, x 200 -> 220;
  3: road, eastbound, y = 0, x 220 -> 400;    4: road, westbound, y = 3.5, x 400 -> 220.
Route 0: dense points every 1 m along y = 0 from x = 0 to 400 (401 points).
One light: stop line centred at (0, 0) facing east, half width 1.75 m, slot 0 of 2, offset 0.
"""

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

LANE_WIDTH = 3.5
ROUTE_LENGTH = 400.0


def _line(x0, x1, y, n=21):
  return np.stack([np.linspace(x0, x1, n), np.full(n, y)], 1)


def synthetic_town() -> SimpleNamespace:
  lanes = np.stack([_line(0, 200, 0.0), _line(200, 0, 3.5), _line(200, 220, 0.0), _line(220, 400, 0.0), _line(400, 220, 3.5)])
  route = _line(0, 400, 0.0, n=401)
  f32 = lambda a: jnp.asarray(np.asarray(a, np.float32)[None])  # noqa: E731  one town axis
  return SimpleNamespace(
      lanes=SimpleNamespace(points=f32(lanes), valid=jnp.ones((1, 5), bool),
                            is_junction=jnp.asarray([[False, False, True, False, False]])),
      routes=SimpleNamespace(points=f32(route[None]), num_points=jnp.asarray([[401]], jnp.int32),
                             length=jnp.asarray([[ROUTE_LENGTH]], jnp.float32)),
      lights=SimpleNamespace(position=f32([[0.0, 0.0]]), direction=f32([0.0]), half_width=f32([1.75]),
                             slot=jnp.asarray([[0]], jnp.int32), num_slots=jnp.asarray([[2]], jnp.int32),
                             offset=f32([0.0]), valid=jnp.asarray([[True]])),
  )


def path(*legs, step=0.5) -> np.ndarray:
  """Positions [T, 2] m along straight legs between the given (x, y) points, `step` m apart."""
  points = [np.asarray(legs[0], float)]
  for a, b in zip(legs[:-1], legs[1:]):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
    points += [a + (b - a) * (i / n) for i in range(1, n + 1)]
  return np.stack(points)
