"""Column ray casting against extruded primitives: one 2-D pass per column, then cheap per-row picks.

Camera pixels and LiDAR beams that share an azimuth share a horizontal ray.
A 3-D ray from (o, z0) with unit horizontal direction d and slope m (rise
per metre of horizontal travel) is

    p(t) = (o + t d, z0 + m t),   t = horizontal distance (m) >= 0.

An extruded primitive (2-D shape S between heights z_lo and z_hi) is hit
where t is inside both the 2-D interval [t_in, t_out] of the horizontal ray
with S and the height interval [t_z0, t_z1] = sorted((z_lo - z0) / m,
(z_hi - z0) / m) (all t when m = 0 and z_lo <= z0 <= z_hi): the entry
point is t_hit = max(t_in, t_z0) if t_hit <= min(t_out, t_z1). This is the
exact 3-D slab test for a box with a vertical axis, and exact for a vertical
cylinder. t_hit = t_in is a side face, t_hit > t_in a top (or bottom) face.

`cast_columns` does the 2-D part once per column: exact slab test for
oriented boxes, exact ray-circle test for cylinders, and keeps the
`max_hits` hits with the smallest t_in (misses and primitives the origin is
inside are dropped). `resolve_rows` then gives, per (row, column), the nearest
of those hits that covers the row's height, and the ground plane z = 0.
Hits beyond the first `max_hits` along a column are never seen: with
buildings and walls in the scene they are almost always occluded.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sensors.scene import Boxes, Cylinders

_TINY = 1e-9


@flax.struct.dataclass
class Primitives:
  """All primitives of a scene, flattened: boxes first, then cylinders (N = K + C)."""

  boxes: Boxes  # [K]
  cylinders: Cylinders  # [C]
  z_range: jax.Array  # [N, 2] m, (bottom, top) of every primitive
  material: jax.Array  # [N] int32
  colour: jax.Array  # [N, 3]


@flax.struct.dataclass
class ColumnHits:
  """The nearest `M` hits of each column's horizontal ray, sorted by t_in."""

  t_in: jax.Array  # [A, M] m, horizontal entry distance; +inf for an empty slot
  t_out: jax.Array  # [A, M] m, horizontal exit distance
  z_range: jax.Array  # [A, M, 2] m, the primitive's (bottom, top)
  primitive: jax.Array  # [A, M] int32 index into Primitives (valid where hit)
  normal: jax.Array  # [A, M, 2] unit outward normal of the side face at t_in, ego frame
  hit: jax.Array  # [A, M] bool


def make_primitives(boxes: Boxes, cylinders: Cylinders) -> Primitives:
  return Primitives(
      boxes=boxes, cylinders=cylinders,
      z_range=jnp.concatenate([boxes.z_range, cylinders.z_range], axis=0),  # [N, 2]
      material=jnp.concatenate([boxes.material, cylinders.material], axis=0),  # [N]
      colour=jnp.concatenate([boxes.colour, cylinders.colour], axis=0))  # [N, 3]


def _box_params(boxes: Boxes, origin: jax.Array) -> jax.Array:
  """[K, 7] per box, stored once: cos yaw, sin yaw, origin in the box frame (x, y), half extents, valid."""
  c, s = jnp.cos(boxes.yaw), jnp.sin(boxes.yaw)  # [K]
  rel = origin[None, :] - boxes.center  # [K, 2]
  px = c * rel[:, 0] + s * rel[:, 1]  # [K] origin in each box's frame
  py = -s * rel[:, 0] + c * rel[:, 1]
  params = jnp.stack([c, s, px, py, boxes.half_extent[:, 0], boxes.half_extent[:, 1],
                      boxes.valid.astype(jnp.float32)], axis=-1)
  return materialize(params)  # not recomputed (trig included) for every column


def _slab(params: jax.Array, dx_world: jax.Array, dy_world: jax.Array):
  """2-D slab test of rays (directions [..., 1] or broadcastable) against boxes (params [..., 7]): t_in, t_out, hit."""
  c, s, px, py, hx, hy, valid = (params[..., i] for i in range(7))
  dx = dx_world * c + dy_world * s  # ray direction in the box frame
  dy = -dx_world * s + dy_world * c
  inv_x = 1.0 / jnp.where(jnp.abs(dx) < _TINY, _TINY, dx)
  inv_y = 1.0 / jnp.where(jnp.abs(dy) < _TINY, _TINY, dy)
  ax, bx = (-hx - px) * inv_x, (hx - px) * inv_x
  ay, by = (-hy - py) * inv_y, (hy - py) * inv_y
  t_in = jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by))
  t_out = jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by))
  return t_in, t_out, (valid > 0.5) & (t_in <= t_out) & (t_in > 0.0)


def _cylinder_params(cylinders: Cylinders, origin: jax.Array) -> jax.Array:
  """[C, 4] per cylinder, stored once: origin - centre (x, y), |origin - centre|^2 - r^2, valid."""
  rel = origin[None, :] - cylinders.center  # [C, 2]
  cc = jnp.sum(rel * rel, axis=-1) - cylinders.radius**2  # [C]
  return materialize(jnp.stack([rel[:, 0], rel[:, 1], cc, cylinders.valid.astype(jnp.float32)], axis=-1))


def _circle(params: jax.Array, dx_world: jax.Array, dy_world: jax.Array):
  """Ray-circle test (params [..., 4]): t_in, t_out, hit."""
  rx, ry, cc, valid = (params[..., i] for i in range(4))
  b = dx_world * rx + dy_world * ry  # d . (o - c)
  disc = b * b - cc
  root = jnp.sqrt(jnp.maximum(disc, 0.0))
  return -b - root, -b + root, (valid > 0.5) & (disc > 0.0) & (-b - root > 0.0)


def cast_columns(primitives: Primitives, origin: jax.Array, direction: jax.Array, max_hits: int) -> ColumnHits:
  """The `max_hits` nearest primitives along each column's horizontal ray.

  Args:
    primitives: boxes and cylinders (ego frame).
    origin: [2] m, ego frame, the sensor's horizontal position.
    direction: [A, 2] unit horizontal ray directions, ego frame.
    max_hits: M, hits kept per column (static).

  Returns:
    `ColumnHits` [A, M], sorted by t_in; t_in = +inf where fewer hits exist.
  """
  box_params = _box_params(primitives.boxes, origin)  # [K, 7]
  cyl_params = _cylinder_params(primitives.cylinders, origin)  # [C, 4]
  num_boxes = box_params.shape[0]
  dx, dy = direction[:, :1], direction[:, 1:]  # [A, 1]
  tb_in, _, hit_b = _slab(box_params[None], dx, dy)  # [A, K]
  tc_in, _, hit_c = _circle(cyl_params[None], dx, dy)  # [A, C]
  key = jnp.concatenate([jnp.where(hit_b, tb_in, jnp.inf), jnp.where(hit_c, tc_in, jnp.inf)], axis=1)  # [A, N]
  num = key.shape[1]
  m = min(max_hits, num)
  neg, index = jax.lax.top_k(-key, m)  # [A, M], nearest first
  t_in_m = -neg  # [A, M]
  hit_m = jnp.isfinite(t_in_m)
  # Exit distances of the kept hits only.
  is_box = index < num_boxes
  _, tb_out, _ = _slab(box_params[jnp.minimum(index, num_boxes - 1)], dx, dy)  # [A, M]
  if cyl_params.shape[0]:
    _, tc_out, _ = _circle(cyl_params[jnp.clip(index - num_boxes, 0, cyl_params.shape[0] - 1)], dx, dy)
    t_out_m = jnp.where(is_box, tb_out, tc_out)
  else:
    t_out_m = tb_out
  z_range = primitives.z_range[index]  # [A, M, 2]
  normal = _entry_normals(primitives, origin, direction, index, t_in_m)  # [A, M, 2]
  if m < max_hits:  # fewer primitives than slots: pad with empty slots
    pad = max_hits - m
    t_in_m = jnp.pad(t_in_m, ((0, 0), (0, pad)), constant_values=jnp.inf)
    t_out_m = jnp.pad(t_out_m, ((0, 0), (0, pad)))
    z_range = jnp.pad(z_range, ((0, 0), (0, pad), (0, 0)))
    index = jnp.pad(index, ((0, 0), (0, pad)))
    normal = jnp.pad(normal, ((0, 0), (0, pad), (0, 0)))
    hit_m = jnp.pad(hit_m, ((0, 0), (0, pad)))
  return ColumnHits(t_in=t_in_m, t_out=t_out_m, z_range=z_range, primitive=index.astype(jnp.int32), normal=normal,
                    hit=hit_m)


def _entry_normals(primitives: Primitives, origin, direction, index, t_in) -> jax.Array:
  """Outward normal [A, M, 2] of the face each kept ray enters (recomputed for the kept hits only)."""
  boxes, cylinders = primitives.boxes, primitives.cylinders
  k = boxes.center.shape[0]
  is_box = index < k  # [A, M]
  bi = jnp.minimum(index, k - 1)  # [A, M]
  ci = jnp.clip(index - k, 0, max(cylinders.center.shape[0] - 1, 0))
  point = origin[None, None, :] + jnp.where(jnp.isfinite(t_in), t_in, 0.0)[..., None] * direction[:, None, :]  # [A, M, 2]
  # Boxes: the entry face is the one whose local coordinate is at its half extent.
  yaw = boxes.yaw[bi]  # [A, M]
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  rel = point - boxes.center[bi]  # [A, M, 2]
  lx = (c * rel[..., 0] + s * rel[..., 1]) / boxes.half_extent[bi][..., 0]  # [A, M] in [-1, 1]
  ly = (-s * rel[..., 0] + c * rel[..., 1]) / boxes.half_extent[bi][..., 1]
  on_x = jnp.abs(lx) >= jnp.abs(ly)
  nx_local = jnp.where(on_x, jnp.sign(lx), 0.0)  # [A, M]
  ny_local = jnp.where(on_x, 0.0, jnp.sign(ly))
  box_normal = jnp.stack([c * nx_local - s * ny_local, s * nx_local + c * ny_local], axis=-1)  # [A, M, 2]
  if cylinders.center.shape[0] == 0:
    return box_normal
  radial = point - cylinders.center[ci]  # [A, M, 2]
  cyl_normal = radial / jnp.maximum(jnp.linalg.norm(radial, axis=-1, keepdims=True), _TINY)
  return jnp.where(is_box[..., None], box_normal, cyl_normal)


@flax.struct.dataclass
class RowHits:
  """What each (row, column) ray sees."""

  t: jax.Array  # [R, A] m, horizontal distance to the surface; +inf for sky
  slot: jax.Array  # [R, A] int32 index into the column's M hits (0 when not a primitive)
  primitive: jax.Array  # [R, A] bool, the ray ends on a primitive (slot is meaningful)
  top_face: jax.Array  # [R, A] bool, the primitive is seen through its top (or bottom) face
  ground: jax.Array  # [R, A] bool, the ray ends on the ground plane
  words: jax.Array  # [R, A, K] int32, the winner's attribute words (hit_words or ground_words; 0 for sky)


_TAG_BITS = 4  # low bits of the packed key: 3 bits of slot, 1 top-face bit
_NO_HIT = np.iinfo(np.int32).max


def materialize(x: jax.Array) -> jax.Array:
  """x (int32 or float), computed once and stored.

  XLA:CPU re-fuses (recomputes) element-wise chains, broadcasts and gathers
  into every consumer, per element, and drops optimization barriers; a
  reduction is always stored. So x goes through min(stack([x, top]), axis=0),
  which is x (top = INT32_MAX or +inf). Use it on small per-column arrays
  before they are broadcast over rows, and on gathers with several consumers.
  """
  top = _NO_HIT if jnp.issubdtype(x.dtype, jnp.integer) else jnp.inf
  return jnp.min(jnp.stack([x, jnp.full_like(x, top)], axis=0), axis=0)


def resolve_rows(hits: ColumnHits, height: float, slope: jax.Array, hit_words: jax.Array | None = None,
                 ground_words: jax.Array | None = None) -> RowHits:
  """Nearest surface per (row, column): a covering primitive hit or the ground plane z = 0.

  The M slots are scanned in an unrolled loop of element-wise ops over
  [R, A]. Each candidate's key is the float32 bit pattern of its (positive)
  entry distance with the low 4 bits replaced by (slot, top-face flag);
  positive float32 bit patterns order like the floats, so a running integer
  minimum gives the distance (to 16 ulp, about 2e-6 relative), the slot and
  the face at once. The ground is one more candidate (slot 7 is reserved for
  it, so M <= 7). The key and the winner's attribute words (a select chain
  over the slots) are each `materialize`d once.

  Args:
    hits: `ColumnHits` [A, M] of the columns' horizontal rays (M <= 7).
    height: z0, the sensor's height above the ground (m).
    slope: [R, A] rise per horizontal metre of each ray (tan of its elevation).
    hit_words: [A, M, K] int32 attributes of each column hit (default: none, K = 0).
    ground_words: [R, A, K] int32 attributes of each ray's ground point (default: 0).

  Returns:
    `RowHits` [R, A]; words are 0 for the sky.
  """
  num_slots = hits.t_in.shape[1]
  assert num_slots <= 7, "the packed key holds 3 slot bits and slot 7 is the ground"
  rows, cols = slope.shape
  hits = jax.tree.map(materialize, hits)  # per-column inputs of the per-pixel loop, stored once
  inv = 1.0 / jnp.where(jnp.abs(slope) < _TINY, jnp.where(slope < 0, -_TINY, _TINY), slope)  # [R, A]
  mask = ~((1 << _TAG_BITS) - 1)

  def key_of(t, tag):
    return (jax.lax.bitcast_convert_type(jnp.minimum(t, 1e30), jnp.int32) & mask) | tag

  t_ground = -height * inv  # [R, A], > 0 where the ray looks down
  key = jnp.where(t_ground > 0.0, key_of(jnp.abs(t_ground), 2 * 7), _NO_HIT)  # [R, A]
  for j in range(num_slots):
    t_in = hits.t_in[None, :, j]  # [1, A]
    ta = (hits.z_range[None, :, j, 0] - height) * inv  # [R, A]
    tb = (hits.z_range[None, :, j, 1] - height) * inv
    entry = jnp.maximum(t_in, jnp.minimum(ta, tb))  # [R, A]
    covers = hits.hit[None, :, j] & (entry <= jnp.minimum(hits.t_out[None, :, j], jnp.maximum(ta, tb)))
    top = (entry > t_in + 1e-4).astype(jnp.int32)
    key = jnp.minimum(key, jnp.where(covers, key_of(entry, 2 * j + top), _NO_HIT))
  key = materialize(key)  # [R, A]
  found = key < _NO_HIT
  index = (key >> 1) & 7
  ground = found & (index == 7)
  is_obj = found & ~ground
  t = jnp.where(found, jax.lax.bitcast_convert_type(key & mask, jnp.float32), jnp.inf)
  slot = jnp.where(is_obj, index, 0)
  words = jnp.zeros((rows, cols, 0), jnp.int32)
  if hit_words is not None:
    hit_words = materialize(hit_words)  # [A, M, K], not recomputed per pixel
    picked = []
    for k in range(hit_words.shape[-1]):
      w = jnp.zeros((rows, cols), jnp.int32) if ground_words is None else jnp.where(ground, ground_words[..., k], 0)
      for j in range(num_slots):
        w = jnp.where(is_obj & (index == j), hit_words[None, :, j, k], w)
      picked.append(materialize(w))
    words = jnp.stack(picked, axis=-1)
  return RowHits(t=t, slot=slot, primitive=is_obj, top_face=is_obj & ((key & 1) == 1), ground=ground, words=words)
