"""Encodings that the sensors render and the network reads, with no network code.

  bev_histogram, point_cells        TransFuser's LiDAR BEV histogram (histogram.py)
  CenterNetTargets, draw_centernet_targets, decode_detections, yaw_to_bin, bin_to_yaw, gaussian_radius
                                    CenterNet box targets on the BEV label grid and their decoding (centernet.py)
  token_grids, num_tokens           the camera and BEV token grids (tokens.py); a token's side in px is
                                    `config.model.token_px` (`mfjax.configs.TRUNK_STRIDE` * patch_size)

`mfjax.sensors` and `mfjax.models` both import these; neither imports the other for them.
"""

from mfjax.encodings.centernet import (CenterNetTargets, bin_to_yaw, decode_detections, draw_centernet_targets,
                                       gaussian_radius, yaw_to_bin)
from mfjax.encodings.histogram import bev_histogram, point_cells
from mfjax.encodings.tokens import num_tokens, token_grids

__all__ = [
    "CenterNetTargets",
    "bev_histogram",
    "bin_to_yaw",
    "decode_detections",
    "draw_centernet_targets",
    "gaussian_radius",
    "num_tokens",
    "point_cells",
    "token_grids",
    "yaw_to_bin",
]
