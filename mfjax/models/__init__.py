"""The MaskFuser network and its parts.

  MaskFuser                         the whole network (maskfuser.py)
  Stem, RegNetStage, RegNetTrunk    CNN trunk pieces (backbone.py)
  LidarEncoder, PointPillars, bev_histogram   LiDAR input encoders (lidar_encoder.py)
  PerceptionDecoder, CenterNetHead, ReconstructionHead, WaypointGRU   heads (heads.py)
  draw_centernet_targets, decode_detections   CenterNet targets and decoding (detection.py)
"""

from mfjax.models.backbone import RegNetStage, RegNetTrunk, Stem
from mfjax.models.detection import decode_detections, draw_centernet_targets
from mfjax.models.heads import CenterNetHead, PerceptionDecoder, ReconstructionHead, WaypointGRU
from mfjax.models.lidar_encoder import LidarEncoder, PointPillars, bev_histogram
from mfjax.models.maskfuser import MaskFuser, check_inputs, num_tokens, polar_grids, reconstruction_targets, token_grids

__all__ = [
    "CenterNetHead",
    "LidarEncoder",
    "MaskFuser",
    "PerceptionDecoder",
    "PointPillars",
    "ReconstructionHead",
    "RegNetStage",
    "RegNetTrunk",
    "Stem",
    "WaypointGRU",
    "bev_histogram",
    "check_inputs",
    "decode_detections",
    "draw_centernet_targets",
    "num_tokens",
    "polar_grids",
    "reconstruction_targets",
    "token_grids",
]
