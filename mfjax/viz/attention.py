"""Joint-token attention maps of the shared ViT, re-projected onto the range view and the BEV (paper's figure).

    attention, predictions = joint_attention(config, params, inputs)     # [B, layers, N, N], head-averaged
    plot_attention(config, image, lidar_bev, attention[0, -1], queries, "attention.png")

The weights are the ones the network used: `MultiHeadAttention` sows the
head-averaged softmax of every block into the 'intermediates' collection
(`mfjax.layers.attention`), and this module only reads them. Row q of a
block's [N, N] map is how query token q spreads its attention over the
joint sequence: the first ih * iw keys are the image tokens (row-major over
the 5 x 22 grid at the paper preset), the rest the BEV tokens (8 x 8). Each
image token covers a patch of model.token_px (8 * patch_size) pixels of the
stitched camera, each BEV token model.token_px cells of the LiDAR histogram (LiDAR frame,
row 0 farthest, forward up, column 0 leftmost), so a key's weight is
painted over its patch.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mfjax.configs import Config  # noqa: E402
from mfjax.encodings import token_grids  # noqa: E402


def encoder_attention(state: dict, config: Config) -> jax.Array:
  """[B, layers, N, N] head-averaged attention of the shared ViT's blocks, from an apply's 'intermediates' collection."""
  if config.model.architecture != "maskfuser" or config.model.late_fusion != "vit_shared":
    raise ValueError(f"joint-token attention needs the shared ViT (late_fusion 'vit_shared'); {config.name!r} has "
                     f"architecture {config.model.architecture!r}, late_fusion {config.model.late_fusion!r}")
  blocks = state["intermediates"]["encoder"]["encoder"]
  weights = [blocks[f"block_{i}"]["attention"]["weights"][0] for i in range(config.model.vit_layers)]
  return jax.numpy.stack(weights, axis=1)


def joint_attention(config: Config, params, inputs, token_keep=None):
  """One driving forward pass: (attention [B, layers, N, N] of the shared ViT, Predictions)."""
  from mfjax.models import build_model

  model = build_model(config)

  @jax.jit
  def run(params, inputs, token_keep):
    (predictions, _), state = model.apply(params, inputs, token_keep=token_keep, mutable=["intermediates"])
    return encoder_attention(state, config), predictions

  return run(params, inputs, token_keep)


def parse_query(text: str, config: Config) -> tuple[str, int, int]:
  """'bev:R,C' or 'image:R,C' (token row, column) -> (modality, row, col), checked against the token grids."""
  (ih, iw), (bh, bw) = token_grids(config)
  try:
    modality, rc = text.split(":")
    row, col = (int(v) for v in rc.split(","))
  except ValueError as error:
    raise ValueError(f"query {text!r} must read 'bev:ROW,COL' or 'image:ROW,COL'") from error
  rows, cols = {"image": (ih, iw), "bev": (bh, bw)}.get(modality, (0, 0))
  if not (0 <= row < rows and 0 <= col < cols):
    raise ValueError(f"query {text!r}: the image token grid is {ih} x {iw}, the BEV grid {bh} x {bw}")
  return modality, row, col


def query_index(config: Config, modality: str, row: int, col: int) -> int:
  """Position of a token in the joint sequence (image tokens first, row-major)."""
  (ih, iw), (bh, bw) = token_grids(config)
  return row * iw + col if modality == "image" else ih * iw + row * bw + col


def default_queries(config: Config) -> list[tuple[str, int, int]]:
  """The BEV token just ahead of the ego (bottom-centre of the BEV) and the image token at the view's centre."""
  (ih, iw), (bh, bw) = token_grids(config)
  return [("bev", bh - 1, bw // 2), ("image", ih // 2, iw // 2)]


def split_row(config: Config, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """[N] attention of one query -> (image map [ih, iw], BEV map [bh, bw])."""
  (ih, iw), (bh, bw) = token_grids(config)
  return row[: ih * iw].reshape(ih, iw), row[ih * iw:].reshape(bh, bw)


def plot_attention(config: Config, image: np.ndarray, lidar_bev: np.ndarray, attention: np.ndarray,
                   queries: Sequence[tuple[str, int, int]], path: str, title: str = "") -> str:
  """One row per query: its attention over the camera (range view) and over the LiDAR BEV.

  Args:
    image: [H, W, 3] in [0, 1]; lidar_bev: [S, S, 2] histogram; attention: [N, N] one block's map.
    queries: (modality, token row, token col) each; the query's own patch is outlined.

  Each key patch is coloured by its weight over the panel's largest weight (inferno), with
  opacity 0.9 * sqrt of that ratio, so unattended patches show the sensor underneath; the
  panel's title gives its share of the query's attention, so panels compare by that share.
  """
  px = config.model.token_px
  attention = np.asarray(attention, np.float64)
  bev_gray = np.clip(np.asarray(lidar_bev).sum(-1), 0, 1)  # [S, S]
  fig, axes = plt.subplots(len(queries), 2, figsize=(13, 3.7 * len(queries)),
                           gridspec_kw={"width_ratios": [image.shape[1] / image.shape[0], 1.0]}, squeeze=False)
  for q, (modality, r, c) in enumerate(queries):
    row = attention[query_index(config, modality, r, c)]
    image_map, bev_map = split_row(config, row)
    for k, (ax, base, amap, name) in enumerate(((axes[q, 0], image, image_map, "image"),
                                                 (axes[q, 1], bev_gray, bev_map, "bev"))):
      ax.imshow(base, cmap=None if base.ndim == 3 else "gray", interpolation="nearest")
      weight = np.kron(amap, np.ones((px, px))) / max(amap.max(), 1e-12)  # each key's weight, 1 = the panel's largest
      overlay = plt.get_cmap("inferno")(weight)
      overlay[..., 3] = 0.9 * np.sqrt(weight)  # unattended patches stay see-through
      ax.imshow(overlay, interpolation="nearest")
      if name == modality:
        ax.add_patch(plt.Rectangle((c * px - 0.5, r * px - 0.5), px, px, fill=False, edgecolor="cyan", linewidth=2))
      share = amap.sum()
      label = "range view (camera)" if name == "image" else "BEV (LiDAR)"
      ax.set_title(f"query {modality}[{r},{c}] -> {label}\n{100 * share:.0f} % of its attention", fontsize=9)
      ax.set_xticks([])
      ax.set_yticks([])
  if title:
    fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path
