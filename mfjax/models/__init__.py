"""The MaskFuser network and its parts.

  MaskFuser                         the whole network (maskfuser.py)
  TransFuser, target_point_bev      TransFuser 2022 and its per-stage-fusion relatives (transfuser.py)
  build_model, parameter_count, variant_table   the network of a config, its size, every row (factory.py)
  Stem, RegNetStage, RegNetTrunk    CNN trunk pieces (backbone.py)
  LidarEncoder, PointPillars        LiDAR input encoders (lidar_encoder.py)
  PerceptionDecoder, CenterNetHead, ReconstructionHead, WaypointGRU, JoinGRU   heads (heads.py)

The encodings the sensors share with the network (the LiDAR histogram,
CenterNet targets and decoding, token grids) are `mfjax.encodings`.
"""

from mfjax.models.backbone import RegNetStage, RegNetTrunk, Stem
from mfjax.models.heads import CenterNetHead, JoinGRU, PerceptionDecoder, ReconstructionHead, WaypointGRU
from mfjax.models.lidar_encoder import LidarEncoder, PointPillars
from mfjax.models.maskfuser import MaskFuser, check_inputs, polar_grids, reconstruction_targets
from mfjax.models.transfuser import TransFuser, target_point_bev
from mfjax.models.factory import ARCHITECTURES, Model, build_model, parameter_count, variant_table

__all__ = [
    "ARCHITECTURES",
    "CenterNetHead",
    "JoinGRU",
    "LidarEncoder",
    "MaskFuser",
    "Model",
    "PerceptionDecoder",
    "PointPillars",
    "ReconstructionHead",
    "RegNetStage",
    "RegNetTrunk",
    "Stem",
    "TransFuser",
    "WaypointGRU",
    "build_model",
    "check_inputs",
    "parameter_count",
    "polar_grids",
    "reconstruction_targets",
    "target_point_bev",
    "variant_table",
]
