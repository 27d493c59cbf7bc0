"""Joint-token attention maps of the shared ViT, re-projected onto the range view and the BEV (paper's figure).

    attention, predictions = joint_attention(config, params, inputs)     # [B, layers, N, N], head-averaged
    attention, predictions = frame_set_attention(config, params, frames.inputs, block=-1)  # [F, N, N], any F
    plot_attention(config, image, lidar_bev, attention[0, -1], queries, "attention.png")
    plot_situations(config, inputs, attention[:, -1], predictions, names, "situations.png")  # the paper's figure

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

The paper's figure ("Averaging attention visualization on joint tokens")
averages over the queries: `plot_situations` paints, per driving situation
(`mfjax.eval.situations`), the attention each key receives averaged over
every query token of the joint sequence, beside the BEV, depth and
semantics the network predicts for that frame.
"""

from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=4)
def _attention_forward(config: Config):
  """The jitted driving forward pass that returns the shared ViT's attention, one per config (compiled once per
  input shape, however many batches go through it)."""
  from mfjax.models import build_model

  model = build_model(config)

  @jax.jit
  def run(params, inputs, token_keep):
    (predictions, _), state = model.apply(params, inputs, token_keep=token_keep, mutable=["intermediates"])
    return encoder_attention(state, config), predictions

  return run


def joint_attention(config: Config, params, inputs, token_keep=None):
  """One driving forward pass: (attention [B, layers, N, N] of the shared ViT, Predictions)."""
  return _attention_forward(config)(params, inputs, token_keep)


def frame_set_attention(config: Config, params, inputs, block: int, batch: int = 32):
  """`joint_attention` over a frame set of any length F: (attention [F, N, N] of ViT block `block`, Predictions
  [F, ...]), as numpy. Runs minibatches of `batch`, the last padded with the final frame, so every call has one
  shape (one compile)."""
  count = len(np.asarray(inputs.image))
  attention, predictions = [], []
  for start in range(0, count, batch):
    index = np.minimum(np.arange(start, start + batch), count - 1)
    keep = slice(0, min(batch, count - start))
    a, p = joint_attention(config, params, jax.tree.map(lambda x: np.asarray(x)[index], inputs))
    attention.append(np.asarray(a[:, block])[keep])
    predictions.append(jax.tree.map(lambda x: np.asarray(x)[keep], p))
  return np.concatenate(attention), jax.tree.map(lambda *x: np.concatenate(x), *predictions)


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


def _save(fig, path: str, title: str = "", dpi: int = 110) -> str:
  if title:
    fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=dpi)
  plt.close(fig)
  return path


def _paint(ax, base: np.ndarray, amap: np.ndarray, px: int) -> None:
  """`base` ([H, W, 3] or [H, W] gray) with each key patch (px x px) coloured by its weight over the largest
  (inferno), at opacity 0.9 * sqrt of that ratio, so unattended patches show the sensor underneath."""
  ax.imshow(base, cmap=None if base.ndim == 3 else "gray", interpolation="nearest")
  weight = np.kron(amap, np.ones((px, px))) / max(amap.max(), 1e-12)  # each key's weight, 1 = the panel's largest
  overlay = plt.get_cmap("inferno")(weight)
  overlay[..., 3] = 0.9 * np.sqrt(weight)
  ax.imshow(overlay, interpolation="nearest")


def averaged_attention(attention: np.ndarray) -> np.ndarray:
  """[..., N, N] one block's maps -> [..., N]: the attention each key receives, averaged over every query."""
  return np.asarray(attention, np.float64).mean(axis=-2)


def camera_share(config: Config, received: np.ndarray) -> np.ndarray:
  """[..., N] attention per key (`averaged_attention`) -> [...]: the share on the image tokens (the first ih * iw)."""
  (ih, iw), _ = token_grids(config)
  return np.asarray(received)[..., : ih * iw].sum(-1)


def plot_situations(config: Config, inputs, attention: np.ndarray, predictions, names: Sequence[str], path: str,
                    title: str = "") -> str:
  """The paper's attention figure: one row per frame, named by its situation.

  Args:
    inputs: SensorInput of K frames (image [K, H, W, 3] in [0, 1], lidar_bev [K, S, S, 2]).
    attention: [K, N, N] one block's head-averaged maps (`joint_attention(...)[0][:, block]`).
    predictions: the network's Predictions for those frames (bev, depth, semantics, waypoints).
    names: K row labels (the situations); the predicted last waypoint (x forward, y left, m) is added to each.

  Columns: the range view and the LiDAR BEV, each painted with the attention its tokens receive averaged over
  every query (`averaged_attention`; each panel scaled to its largest key, its share of the attention in its
  title), then the predicted BEV map, depth and camera semantics (colours of `mfjax.eval.gifs`).
  """
  from mfjax.eval.gifs import BEV_COLOURS, SEMANTIC_COLOURS

  px = config.model.token_px
  images, bevs = np.asarray(inputs.image), np.asarray(inputs.lidar_bev)
  received = averaged_attention(attention)  # [K, N]
  bev_pred = np.asarray(predictions.bev).argmax(-1)  # [K, s, s]
  semantics = np.asarray(predictions.semantics).argmax(-1)  # [K, h, w]
  depth = np.asarray(predictions.depth)  # [K, h, w] in [0, 1]
  waypoints = np.asarray(predictions.waypoints)  # [K, T, 2] m, vehicle frame
  aspect = images.shape[2] / images.shape[1]
  fig, axes = plt.subplots(len(names), 5, figsize=(3.0 * aspect + 9.0, 2.6 * len(names)), squeeze=False,
                           gridspec_kw={"width_ratios": [aspect, 1.0, 1.0, aspect / 2, aspect / 2]})
  for k, name in enumerate(names):
    image_map, bev_map = split_row(config, received[k])
    _paint(axes[k, 0], images[k], image_map, px)
    _paint(axes[k, 1], np.clip(bevs[k].sum(-1), 0, 1), bev_map, px)
    axes[k, 2].imshow(BEV_COLOURS[bev_pred[k]], interpolation="nearest")
    axes[k, 3].imshow(depth[k], cmap="magma", vmin=0.0, vmax=1.0, interpolation="nearest")
    axes[k, 4].imshow(SEMANTIC_COLOURS[semantics[k]], interpolation="nearest")
    x, y = waypoints[k, -1]
    axes[k, 0].set_ylabel(f"{name}\npredicted last waypoint\n({x:.1f}, {y:.1f}) m", fontsize=8)
    for col, label in enumerate((f"range view: {100 * camera_share(config, received[k]):.0f} % of the attention",
                                 f"LiDAR BEV: {100 * bev_map.sum():.0f} %", "predicted BEV", "predicted depth",
                                 "predicted semantics")):
      axes[k, col].set_title(label, fontsize=8)
      axes[k, col].set_xticks([])
      axes[k, col].set_yticks([])
  return _save(fig, path, title, dpi=100)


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
      _paint(ax, base, amap, px)
      if name == modality:
        ax.add_patch(plt.Rectangle((c * px - 0.5, r * px - 0.5), px, px, fill=False, edgecolor="cyan", linewidth=2))
      share = amap.sum()
      label = "range view (camera)" if name == "image" else "BEV (LiDAR)"
      ax.set_title(f"query {modality}[{r},{c}] -> {label}\n{100 * share:.0f} % of its attention", fontsize=9)
      ax.set_xticks([])
      ax.set_yticks([])
  return _save(fig, path, title)
