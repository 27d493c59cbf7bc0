"""Figures of MaskFuser's geometry and masking, for people who would rather look than read.

`plot_mbt_geometry` draws how the stitched camera columns map to azimuths and
which LiDAR BEV cells each MBT stage's polar-ray gather fills.
`plot_masking` draws one sample's camera image and LiDAR BEV with the MAE
token mask over them (removed patches greyed out).
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mfjax.configs import Config  # noqa: E402
from mfjax.encodings import token_grids  # noqa: E402
from mfjax.geometry import camera as camera_geometry  # noqa: E402
from mfjax.layers import polar as polar_ops  # noqa: E402
from mfjax.models.maskfuser import polar_grids  # noqa: E402


def _save(fig, path: str) -> str:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return path


def plot_mbt_geometry(config: Config, path: str) -> str:
  """Writes a PNG: column azimuths of the range view, and each MBT stage's BEV coverage."""
  cam, lid = config.camera, config.lidar
  fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
  u = np.linspace(0.0, cam.width, 500)
  k, _ = camera_geometry.pixel_camera_index(cam, u)
  for index, name in enumerate(("left", "front", "right")[: len(cam.yaws_deg)]):
    sel = k == index
    axes[0].plot(u[sel], np.degrees(camera_geometry.column_azimuth(cam, u[sel])), label=f"{name} camera")
  axes[0].set(xlabel="image column u (px)", ylabel="azimuth (deg, + left)", title=f"stitched view: {camera_geometry.horizontal_fov_deg(cam):.0f} deg")
  axes[0].legend()
  axes[0].grid(alpha=0.3)
  r = lid.range_m
  for stage, (ax, grid) in enumerate(zip(axes[1:], polar_grids(config))):
    size = lid.bev_size // (4 * 2**stage)
    table = polar_ops.polar_to_bev_table(cam, lid, grid, size)
    coverage = table.weights.sum(axis=1).reshape(size, size)
    ax.imshow(coverage, extent=(r / 2, -r / 2, 0, r), cmap="viridis", vmin=0, vmax=1)
    for ring in (grid.min_range, grid.max_range):
      theta = np.linspace(-np.pi / 2, np.pi / 2, 200)
      ax.plot(ring * np.sin(theta), ring * np.cos(theta), "w--", lw=0.8)
    ax.set_xlim(r / 2, -r / 2)
    ax.set_ylim(0, r)
    ax.set(
        xlabel="y (m, left is +)", ylabel="x (m, forward)",
        title=f"MBT stage {stage + 1}: {grid.num_bins} bins x {grid.num_columns} columns, "
        f"{grid.min_range:.1f}-{grid.max_range:.1f} m\non the {size}x{size} LiDAR grid",
    )
  fig.suptitle(f"MaskFuser '{config.name}' preset: polar-ray gather footprint (colour = sum of bilinear weights)", y=1.06)
  return _save(fig, path)


def plot_masking(config: Config, image: np.ndarray, lidar_bev: np.ndarray, mask: np.ndarray, path: str) -> str:
  """Writes a PNG of one sample with its MAE mask.

  Args:
    image: [H, W, 3] in [0, 1]; lidar_bev: [S, S, 2] in [0, 1];
    mask: [N] token mask (1 = removed), image tokens first.
  """
  (ih, iw), (bh, bw) = token_grids(config)
  px = config.model.token_px
  mask = np.asarray(mask)
  image_mask = np.kron(mask[: ih * iw].reshape(ih, iw), np.ones((px, px)))[..., None]
  bev_mask = np.kron(mask[ih * iw :].reshape(bh, bw), np.ones((px, px)))
  bev = np.asarray(lidar_bev).max(axis=-1)
  fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), gridspec_kw={"width_ratios": [image.shape[1] / image.shape[0], 1]})
  axes[0].imshow(np.where(image_mask > 0, 0.5, np.asarray(image)))
  axes[0].set_title(f"camera: {int(mask[: ih * iw].sum())}/{ih * iw} tokens removed")
  axes[1].imshow(np.where(bev_mask > 0, 0.5, bev), cmap="gray", vmin=0, vmax=1)
  axes[1].set_title(f"LiDAR BEV: {int(mask[ih * iw :].sum())}/{bh * bw} tokens removed")
  for ax in axes:
    ax.set_xticks([])
    ax.set_yticks([])
  fig.suptitle(f"MAE masking over the joint sequence of {mask.size} tokens ({100 * mask.mean():.0f} % removed)")
  return _save(fig, path)
