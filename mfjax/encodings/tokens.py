"""Token-grid arithmetic: how many tokens cover the camera and the LiDAR BEV, and how large each one is.

MaskFuser's trunk maps the camera image and the LiDAR BEV to feature maps
`mfjax.configs.TRUNK_STRIDE` = 8 times smaller; a token is `model.patch_size` x
`model.patch_size` feature cells, so one token covers a square of
`model.token_px` = 8 * patch_size camera px or BEV cells (paper: 32). Tokens
are row-major within each grid, the image grid first, then the BEV grid.
The sensor damage of `mfjax.sensors.damage` blanks these same squares.
"""

from __future__ import annotations

from mfjax.configs import Config


def token_grids(config: Config) -> tuple[tuple[int, int], tuple[int, int]]:
  """(image token grid (rows, columns), BEV token grid): paper ((5, 22), (8, 8))."""
  px = config.model.token_px
  return (config.camera.height // px, config.camera.width // px), (config.lidar.bev_size // px,) * 2


def num_tokens(config: Config) -> int:
  """Tokens of the joint sequence (paper: 5 * 22 + 8 * 8 = 174)."""
  (ih, iw), (bh, bw) = token_grids(config)
  return ih * iw + bh * bw
