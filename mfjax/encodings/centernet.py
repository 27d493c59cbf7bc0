"""CenterNet targets and decoding for the BEV vehicle detection task, in pure JAX.

The sensors draw the targets from the scene's boxes (`mfjax.sensors.bev_labels`),
the losses read them, and `decode_detections` turns the network's CenterNet
head outputs back into boxes.

Grid and frames follow `mfjax.geometry.bev`: the label grid has `size` cells
per side over the LiDAR BEV extent (x in [0, R) ahead of the LiDAR mount,
y in [-R/2, R/2), R = lidar.range_m, metres, LiDAR frame, x forward, y left);
row 0 is the farthest row, column 0 the leftmost. A box centre at (x, y) has
the continuous cell coordinates (row, col) = metres_to_cells(x, y); its cell
is (floor(row), floor(col)).

Boxes are [K, 5] = (x, y, length, width, yaw): centre in metres in the LiDAR
frame, full length along the heading and full width in metres, yaw in radians
counter-clockwise from +x (towards +y, left).

Per-cell targets (TransFuser 2022 `get_targets`, one class):
  heatmap: max over objects of a Gaussian centred on the object's integer
    cell, radius r = max(2, floor(gaussian_radius(half length, half width)))
    in cells (TransFuser feeds CARLA half extents), sigma = (2r + 1) / 6,
    support |d_row|, |d_col| <= r; exactly 1 at every centre cell.
  yaw_class / box_regression: written at centre cells only (the last valid box
    wins when two share a cell, as in TransFuser's loop);
    box_regression = (length m, width m, row - floor(row), col - floor(col),
    yaw residual rad).
Yaw bins (num_bins of 2 pi / num_bins): bin b is centred on b * 2 pi / num_bins
and covers half a bin either side ("shift by half a bin"); the residual is the
wrapped difference to the bin centre, in [-pi / num_bins, pi / num_bins).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.configs import LidarConfig
from mfjax.geometry.bev import cell_size_m, metres_to_cells

MIN_RADIUS = 2  # cells; TransFuser's max(2, int(radius))


@flax.struct.dataclass
class CenterNetTargets:
  """Detection labels of one frame (add a batch axis with vmap); names match `Labels`."""

  heatmap: jax.Array  # [s, s] float32 in [0, 1], 1 at centre cells
  yaw_class: jax.Array  # [s, s] int32 in [0, num_yaw_bins); 0 off centres
  box_regression: jax.Array  # [s, s, 5] length, width (m), offset row, col (cells), yaw residual (rad)
  center_mask: jax.Array  # [s, s] float32, 1 at object-centre cells


def wrap_angle(angle: jax.Array) -> jax.Array:
  """Wraps radians to [-pi, pi)."""
  return jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def yaw_to_bin(yaw: jax.Array, num_bins: int = 12) -> tuple[jax.Array, jax.Array]:
  """Yaw (rad, any range) -> (bin int32 in [0, num_bins), residual rad in [-w/2, w/2)), w = 2 pi / num_bins."""
  yaw = jnp.asarray(yaw, jnp.float32)
  width = 2.0 * jnp.pi / num_bins
  shifted = jnp.mod(yaw + 0.5 * width, 2.0 * jnp.pi)  # [0, 2 pi)
  bins = jnp.floor(shifted / width).astype(jnp.int32) % num_bins
  residual = wrap_angle(yaw - bins.astype(jnp.float32) * width)
  return bins, residual


def bin_to_yaw(bins: jax.Array, residual: jax.Array, num_bins: int = 12) -> jax.Array:
  """Inverse of `yaw_to_bin`: bin centre + residual, wrapped to [-pi, pi) rad."""
  width = 2.0 * jnp.pi / num_bins
  return wrap_angle(jnp.asarray(bins, jnp.float32) * width + residual)


def gaussian_radius(height: jax.Array, width: jax.Array, min_overlap: float = 0.1) -> jax.Array:
  """CenterNet's Gaussian radius (cells) for a box of `height` x `width` cells.

  The minimum of the three quadratic-root cases of CornerNet/CenterNet (with
  their `(b + sqrt(b^2 - 4ac)) / 2` form, as mmdet and TransFuser use it),
  floored to an integer and at least `MIN_RADIUS`.

  Returns:
    int32 array, the broadcast shape of height and width.
  """
  h = jnp.maximum(jnp.asarray(height, jnp.float32), 0.0)
  w = jnp.maximum(jnp.asarray(width, jnp.float32), 0.0)
  b1 = h + w
  c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
  r1 = (b1 + jnp.sqrt(jnp.maximum(b1**2 - 4 * c1, 0.0))) / 2
  b2 = 2 * (h + w)
  c2 = (1 - min_overlap) * w * h
  r2 = (b2 + jnp.sqrt(jnp.maximum(b2**2 - 16 * c2, 0.0))) / 2
  a3 = 4 * min_overlap
  b3 = -2 * min_overlap * (h + w)
  c3 = (min_overlap - 1) * w * h
  r3 = (b3 + jnp.sqrt(jnp.maximum(b3**2 - 4 * a3 * c3, 0.0))) / 2
  radius = jnp.minimum(jnp.minimum(r1, r2), r3)
  return jnp.maximum(jnp.floor(radius).astype(jnp.int32), MIN_RADIUS)


def draw_centernet_targets(
    boxes: jax.Array, valid: jax.Array, lidar: LidarConfig, size: int, num_yaw_bins: int = 12
) -> CenterNetTargets:
  """Renders CenterNet targets for one frame (jittable; vmap for a batch).

  Args:
    boxes: [K, 5] (x m, y m, length m, width m, yaw rad), LiDAR frame.
    valid: [K] bool, False for padding rows.
    lidar: grid extent (range_m).
    size: label grid side s (cells).
    num_yaw_bins: yaw classes.

  Returns:
    `CenterNetTargets` on the s x s grid; boxes whose centre falls outside the
    grid are ignored.
  """
  boxes = jnp.asarray(boxes, jnp.float32)  # [K, 5]
  if boxes.shape[0] == 0:
    zeros = jnp.zeros((size, size), jnp.float32)
    return CenterNetTargets(zeros, jnp.zeros((size, size), jnp.int32), jnp.zeros((size, size, 5)), zeros)
  res = cell_size_m(lidar, size)  # m per cell
  row, col = metres_to_cells(lidar, boxes[:, 0], boxes[:, 1], size, xp=jnp)  # [K], continuous
  row_int = jnp.floor(row).astype(jnp.int32)  # [K]
  col_int = jnp.floor(col).astype(jnp.int32)  # [K]
  inside = valid & (row_int >= 0) & (row_int < size) & (col_int >= 0) & (col_int < size)  # [K]

  radius = gaussian_radius(0.5 * boxes[:, 2] / res, 0.5 * boxes[:, 3] / res)  # [K] cells
  sigma = (2.0 * radius + 1.0) / 6.0  # [K]
  cells = jnp.arange(size)
  d_row = cells[None, :, None] - row_int[:, None, None]  # [K, s, 1]
  d_col = cells[None, None, :] - col_int[:, None, None]  # [K, 1, s]
  r = radius[:, None, None]
  in_window = (jnp.abs(d_row) <= r) & (jnp.abs(d_col) <= r) & inside[:, None, None]  # [K, s, s]
  gauss = jnp.exp(-(d_row**2 + d_col**2).astype(jnp.float32) / (2.0 * sigma[:, None, None] ** 2))  # [K, s, s]
  heatmap = jnp.max(jnp.where(in_window, gauss, 0.0), axis=0)  # [s, s]

  # Owner of each centre cell: the last valid box whose centre is there.
  at_centre = (d_row == 0) & (d_col == 0) & inside[:, None, None]  # [K, s, s]
  order = jnp.arange(1, boxes.shape[0] + 1, dtype=jnp.int32)[:, None, None]  # [K, 1, 1]
  owner = jnp.max(jnp.where(at_centre, order, 0), axis=0) - 1  # [s, s], -1 = no centre
  center_mask = owner >= 0  # [s, s]
  owner = jnp.maximum(owner, 0)

  yaw_bins, yaw_residual = yaw_to_bin(boxes[:, 4], num_yaw_bins)  # [K], [K]
  regression = jnp.stack(
      [boxes[:, 2], boxes[:, 3], row - row_int, col - col_int, yaw_residual], axis=-1
  )  # [K, 5]
  yaw_class = jnp.where(center_mask, yaw_bins[owner], 0)  # [s, s]
  box_regression = jnp.where(center_mask[..., None], regression[owner], 0.0)  # [s, s, 5]
  return CenterNetTargets(
      heatmap=heatmap,
      yaw_class=yaw_class.astype(jnp.int32),
      box_regression=box_regression,
      center_mask=center_mask.astype(jnp.float32),
  )


def decode_detections(
    heatmap_logits: jax.Array,
    yaw_logits: jax.Array,
    regression: jax.Array,
    lidar: LidarConfig,
    k: int = 32,
    threshold: float = 0.3,
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Boxes from CenterNet outputs of one frame (jittable; vmap for a batch).

  Peaks are cells equal to the 3x3 max-pool of sigmoid(heatmap); the top `k`
  peaks by score are returned, `valid` where the score exceeds `threshold`.

  Args:
    heatmap_logits: [s, s] logits.
    yaw_logits: [s, s, num_yaw_bins] logits.
    regression: [s, s, 5] as in `CenterNetTargets.box_regression`.
    lidar: grid extent.
    k: boxes returned (k <= s * s).
    threshold: minimum confidence.

  Returns:
    boxes [k, 5] (x m, y m, length m, width m, yaw rad in [-pi, pi)), LiDAR
    frame; scores [k] in (0, 1), descending; valid [k] bool.
  """
  size = heatmap_logits.shape[0]
  num_bins = yaw_logits.shape[-1]
  res = cell_size_m(lidar, size)
  scores = jax.nn.sigmoid(heatmap_logits.astype(jnp.float32))  # [s, s]
  pooled = jax.lax.reduce_window(scores, -jnp.inf, jax.lax.max, (3, 3), (1, 1), "SAME")  # [s, s]
  peak_scores = jnp.where(scores >= pooled, scores, 0.0).reshape(-1)  # [s*s]
  top_scores, flat = jax.lax.top_k(peak_scores, k)  # [k], [k]
  rows, cols = flat // size, flat % size  # [k]
  reg = regression.reshape(-1, 5)[flat].astype(jnp.float32)  # [k, 5]
  yaw_bin = jnp.argmax(yaw_logits.reshape(-1, num_bins)[flat], axis=-1)  # [k]
  x = lidar.range_m - (rows + reg[:, 2]) * res  # [k] m
  y = 0.5 * lidar.range_m - (cols + reg[:, 3]) * res  # [k] m
  yaw = bin_to_yaw(yaw_bin, reg[:, 4], num_bins)  # [k] rad
  boxes = jnp.stack([x, y, reg[:, 0], reg[:, 1], yaw], axis=-1)  # [k, 5]
  return boxes, top_scores, top_scores > threshold
