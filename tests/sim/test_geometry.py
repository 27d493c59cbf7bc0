"""Oriented boxes and frames against plain numpy references."""

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim import geometry


def _corners(c, yaw, half):
  signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
  R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
  return c + (signs * half) @ R.T


def _segments_intersect(p1, p2, q1, q2):
  def orient(a, b, c):
    return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
  return orient(p1, p2, q1) != orient(p1, p2, q2) and orient(q1, q2, p1) != orient(q1, q2, p2)


def _inside(point, poly):
  # Convex, counter-clockwise polygon: the point is left of every edge.
  for i in range(4):
    a, b = poly[i], poly[(i + 1) % 4]
    if (b[0] - a[0]) * (point[1] - a[1]) - (b[1] - a[1]) * (point[0] - a[0]) < 0:
      return False
  return True


def brute_force_overlap(pa, pb):
  """Polygons overlap iff two edges cross or one polygon holds a vertex of the other."""
  for i in range(4):
    for j in range(4):
      if _segments_intersect(pa[i], pa[(i + 1) % 4], pb[j], pb[(j + 1) % 4]):
        return True
  return _inside(pa[0], pb) or _inside(pb[0], pa)


def test_box_overlap_matches_brute_force_polygons():
  rng = np.random.default_rng(0)
  n = 3000
  ca = rng.uniform(-4, 4, (n, 2))
  cb = rng.uniform(-4, 4, (n, 2))
  ya, yb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
  ha, hb = rng.uniform(0.2, 3.0, (n, 2)), rng.uniform(0.2, 3.0, (n, 2))
  got = np.asarray(jax.jit(geometry.boxes_overlap)(ca, ya, ha, cb, yb, hb))
  want = np.array([brute_force_overlap(_corners(ca[i], ya[i], ha[i]), _corners(cb[i], yb[i], hb[i])) for i in range(n)])
  # Both outcomes are well represented, and they agree everywhere.
  assert 0.2 < want.mean() < 0.8
  np.testing.assert_array_equal(got, want)


def test_box_corners_match_numpy_and_are_counter_clockwise():
  c, yaw, half = np.array([3.0, -2.0]), 0.7, np.array([2.0, 1.0])
  got = np.asarray(geometry.box_corners(jnp.asarray(c), jnp.asarray(yaw), jnp.asarray(half)))
  np.testing.assert_allclose(got, _corners(c, yaw, half), atol=1e-5)
  area = 0.5 * np.sum(got[:, 0] * np.roll(got[:, 1], -1) - np.roll(got[:, 0], -1) * got[:, 1])
  np.testing.assert_allclose(area, 4 * half[0] * half[1], rtol=1e-5)


def test_frames_invert_and_rotate_the_right_way():
  rng = np.random.default_rng(1)
  pts = rng.normal(size=(50, 2)) * 10
  origin, yaw = jnp.array([5.0, -3.0]), jnp.asarray(1.1)
  local = geometry.to_local(pts, origin, yaw)
  np.testing.assert_allclose(geometry.to_world(local, origin, yaw), pts, atol=1e-4)
  # A point 10 m ahead along the heading is at (10, 0); one to the left has y > 0.
  ahead = origin + 10 * jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
  left = origin + 3 * jnp.array([-jnp.sin(yaw), jnp.cos(yaw)])
  np.testing.assert_allclose(geometry.to_local(ahead, origin, yaw), [10, 0], atol=1e-5)
  np.testing.assert_allclose(geometry.to_local(left, origin, yaw), [0, 3], atol=1e-5)


def test_polyline_point_interpolates_arc_length():
  points = jnp.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
  cum = jnp.array([0.0, 3.0, 7.0])
  xy, heading = geometry.polyline_point(points, cum, jnp.asarray(5.0))
  np.testing.assert_allclose(xy, [3.0, 2.0], atol=1e-6)
  np.testing.assert_allclose(heading, np.pi / 2, atol=1e-6)
  xy, _ = geometry.polyline_point(points, cum, jnp.asarray(99.0))  # clipped to the end
  np.testing.assert_allclose(xy, [3.0, 4.0], atol=1e-6)
