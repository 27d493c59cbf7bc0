"""Compact storage of (SensorInput, Labels) frames in the replay ring: each field at the dtype it needs.

    stored = compact_frames(frames)        # what the ring (and its checkpoints) hold
    inputs, labels = expand_frames(stored) # what the update reads, float32 again

Per field (one frame; the same with any leading axes):

  image            float32 [0, 1]  -> uint8, round(255 x)  (an 8-bit camera; error <= 1/510)
  lidar_bev        float32 [0, 1]  -> uint8, round(255 x)  (exact for the TransFuser histogram,
                                                            whose values are k / max_count, when
                                                            max_count divides 255: 1, 3, 5, 15, ...,
                                                            up to the float32 rounding of k / max_count)
  depth, heatmap   float32 [0, 1]  -> uint16, round(65535 x) (error <= 7.7e-6; 0 and 1 exact)
  semantics, bev,  int32           -> uint8 (class ids < 256)
  yaw_class
  center_mask      float32 {0, 1}  -> uint8
  target_point, lidar_points, waypoints, box_regression: unchanged (metric values).

At the cpu preset this stores a frame in 120 KB instead of 467 KB (without raw points, which
`DrivingWorld` keeps only for the pillar encoder). Values
outside [0, 1] are clipped: the sensors and label encoders never produce them.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from mfjax.types import Labels, SensorInput

_UNIT_8 = ("image", "lidar_bev")
_UNIT_16 = ("depth", "heatmap")
_INT_8 = ("semantics", "bev", "yaw_class", "center_mask")


def _quantize(x: jnp.ndarray, dtype) -> jnp.ndarray:
  scale = float(jnp.iinfo(dtype).max)
  return jnp.round(jnp.clip(x, 0.0, 1.0) * scale).astype(dtype)


def _dequantize(x: jnp.ndarray) -> jnp.ndarray:
  # A table of correctly rounded k / max (numpy float64, then float32): under jit, XLA rewrites a division
  # by a constant into a multiplication, which is 1 ulp off for some k.
  top = int(jnp.iinfo(x.dtype).max)
  table = (np.arange(top + 1, dtype=np.float64) / top).astype(np.float32)
  return jnp.take(jnp.asarray(table), x.astype(jnp.int32))


def compact_frames(frames: tuple[SensorInput, Any]) -> tuple[SensorInput, Any]:
  """(SensorInput, Labels or None) at their storage dtypes (see the module docstring)."""
  inputs, labels = frames
  inputs = inputs.replace(**{k: _quantize(getattr(inputs, k), jnp.uint8) for k in _UNIT_8})
  if isinstance(labels, Labels):
    labels = labels.replace(**{k: _quantize(getattr(labels, k), jnp.uint16) for k in _UNIT_16},
                            **{k: getattr(labels, k).astype(jnp.uint8) for k in _INT_8})
  return inputs, labels


def expand_frames(stored: tuple[SensorInput, Any]) -> tuple[SensorInput, Any]:
  """The inverse of `compact_frames`: float32 inputs and labels, int32 class ids."""
  inputs, labels = stored
  inputs = inputs.replace(**{k: _dequantize(getattr(inputs, k)) for k in _UNIT_8})
  if isinstance(labels, Labels):
    labels = labels.replace(**{k: _dequantize(getattr(labels, k)) for k in _UNIT_16},
                            **{k: getattr(labels, k).astype(jnp.int32) for k in _INT_8[:3]},
                            center_mask=labels.center_mask.astype(jnp.float32))
  return inputs, labels
