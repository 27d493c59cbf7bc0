"""Planar geometry in JAX: frames, oriented boxes, polylines.

World frame: x east, y north, metres, yaw counter-clockwise from +x in
radians. A pose's local frame is x forward, y left (the vehicle frame).

Oriented box: centre c [2], yaw psi, half extents (a, b) along its own
x and y. Corners: c + R(psi) (+-a, +-b), R(psi) = [[cos, -sin], [sin, cos]].

Overlap uses the separating-axis theorem: two convex polygons are disjoint
iff their projections on one of the edge normals are disjoint. For two
rectangles the candidate axes are the four box axes u1, v1, u2, v2; on an
axis n the projected radius of box (a, b, u, v) is a |u.n| + b |v.n|, and
the boxes overlap on n iff |(c2 - c1).n| <= r1 + r2.

Polylines are [P, 2] point arrays with cumulative arc length cum [P]
(cum[0] = 0); a polyline position is its arc length s in metres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wrap_angle(angle: jax.Array) -> jax.Array:
  """Wraps radians into [-pi, pi)."""
  return (angle + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def rotation(yaw: jax.Array) -> jax.Array:
  """R(yaw): [..., 2, 2], columns are the local x and y axes in the world frame."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def lift(x: jax.Array, ndim: int) -> jax.Array:
  """Prepends unit axes so x has `ndim` axes (explicit broadcasting under strict rank promotion)."""
  x = jnp.asarray(x)
  return x.reshape((1,) * (ndim - x.ndim) + x.shape)


def to_local(points: jax.Array, origin: jax.Array, yaw: jax.Array) -> jax.Array:
  """World points [..., 2] into the frame at `origin` [2] with heading `yaw` []: R(yaw)^T (p - o)."""
  points = jnp.asarray(points)
  d = points - lift(origin, points.ndim)
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def to_world(points: jax.Array, origin: jax.Array, yaw: jax.Array) -> jax.Array:
  """Local points [..., 2] of the frame (origin [2], yaw []) into the world: o + R(yaw) p."""
  points = jnp.asarray(points)
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  x, y = points[..., 0], points[..., 1]
  return lift(origin, points.ndim) + jnp.stack([c * x - s * y, s * x + c * y], -1)


def box_corners(center: jax.Array, yaw: jax.Array, half_extent: jax.Array) -> jax.Array:
  """Corners [..., 4, 2] (counter-clockwise from front-left... front-right) of boxes.

  Args:
    center: [..., 2] m, world frame.
    yaw: [...] rad.
    half_extent: [..., 2] m, half length and half width.
  """
  signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # [4, 2]
  half_extent = jnp.asarray(half_extent)
  local = lift(signs, half_extent.ndim + 1) * half_extent[..., None, :]  # [..., 4, 2]
  c, s = jnp.cos(yaw)[..., None], jnp.sin(yaw)[..., None]
  x, y = local[..., 0], local[..., 1]
  return center[..., None, :] + jnp.stack([c * x - s * y, s * x + c * y], -1)


def boxes_overlap(
    center_a: jax.Array,
    yaw_a: jax.Array,
    half_a: jax.Array,
    center_b: jax.Array,
    yaw_b: jax.Array,
    half_b: jax.Array,
) -> jax.Array:
  """Whether oriented boxes overlap (separating-axis theorem); broadcasts.

  Args:
    center_a, center_b: [..., 2] m. yaw_a, yaw_b: [...] rad.
    half_a, half_b: [..., 2] m half extents.

  Returns:
    [...] bool, True when the closed boxes intersect (touching counts).
  """
  batch = jnp.broadcast_shapes(jnp.shape(center_a)[:-1], jnp.shape(yaw_a), jnp.shape(half_a)[:-1],
                               jnp.shape(center_b)[:-1], jnp.shape(yaw_b), jnp.shape(half_b)[:-1])
  center_a, center_b = jnp.broadcast_to(center_a, batch + (2,)), jnp.broadcast_to(center_b, batch + (2,))
  half_a, half_b = jnp.broadcast_to(half_a, batch + (2,)), jnp.broadcast_to(half_b, batch + (2,))
  yaw_a, yaw_b = jnp.broadcast_to(yaw_a, batch), jnp.broadcast_to(yaw_b, batch)
  ua = jnp.stack([jnp.cos(yaw_a), jnp.sin(yaw_a)], -1)  # [..., 2]
  va = jnp.stack([-jnp.sin(yaw_a), jnp.cos(yaw_a)], -1)
  ub = jnp.stack([jnp.cos(yaw_b), jnp.sin(yaw_b)], -1)
  vb = jnp.stack([-jnp.sin(yaw_b), jnp.cos(yaw_b)], -1)
  d = center_b - center_a

  def dot(p, q):
    return jnp.sum(p * q, -1)

  separated = jnp.zeros(batch, bool)
  for axis in (ua, va, ub, vb):
    ra = half_a[..., 0] * jnp.abs(dot(ua, axis)) + half_a[..., 1] * jnp.abs(dot(va, axis))
    rb = half_b[..., 0] * jnp.abs(dot(ub, axis)) + half_b[..., 1] * jnp.abs(dot(vb, axis))
    separated = separated | (jnp.abs(dot(d, axis)) > ra + rb)
  return ~separated


def polyline_segment(cum: jax.Array, s: jax.Array) -> jax.Array:
  """Index i of the segment [i, i+1] holding arc length s; clipped to [0, P-2]. cum: [P]."""
  i = jnp.sum(cum[1:-1] <= s)  # cum is increasing; number of interior knots at or before s
  return jnp.clip(i, 0, cum.shape[0] - 2)


def polyline_point(points: jax.Array, cum: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Position and heading at arc length s on a polyline (linear between knots).

  Args:
    points: [P, 2] m. cum: [P] m, cumulative arc length. s: [] m, clipped
      to [0, cum[-1]].

  Returns:
    (xy [2] m, heading [] rad of the segment holding s).
  """
  s = jnp.clip(s, 0.0, cum[-1])
  i = polyline_segment(cum, s)
  p0, p1 = points[i], points[i + 1]
  seg = jnp.maximum(cum[i + 1] - cum[i], 1e-6)
  f = jnp.clip((s - cum[i]) / seg, 0.0, 1.0)
  d = p1 - p0
  return p0 + f * d, jnp.arctan2(d[1], d[0])


def point_segment_distance(p: jax.Array, a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Distance from points p [..., 2] to segments a-b [..., 2], and the clamped parameter t in [0, 1]."""
  ab = b - a
  t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
  closest = a + t[..., None] * ab
  return jnp.linalg.norm(p - closest, axis=-1), t
