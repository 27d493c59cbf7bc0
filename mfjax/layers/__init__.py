"""Reusable Flax layers of MaskFuser.

  random_masking, restore_tokens   MAE masking with restore ids (masking.py)
  MBTAttention                     monotonic-to-BEV translation early fusion (mbt.py)
  polar_to_bev, bev_to_polar       explicit polar-ray gathers (polar.py)
  PlainFusion                      TransFuser-style attention baseline (plain_fusion.py)
  MaskedViT, MAEDecoder            masked shared encoder and the MAE decoder (vit.py)
  PatchEmbed, PositionSegmentEmbedding, sincos_2d   unified tokenization (tokens.py)
  TransformerBlock, TransformerEncoder, MultiHeadAttention   (attention.py)
"""

from mfjax.layers.attention import MlpBlock, MultiHeadAttention, TransformerBlock, TransformerEncoder
from mfjax.layers.masking import no_masking, num_kept, per_sample_noise, random_masking, restore_tokens
from mfjax.layers.mbt import MBTAttention
from mfjax.layers.plain_fusion import PlainFusion
from mfjax.layers.polar import GatherTable, PolarGrid, bev_to_polar, polar_to_bev, stage_polar_grid
from mfjax.layers.tokens import PatchEmbed, PositionSegmentEmbedding, sincos_1d, sincos_2d
from mfjax.layers.vit import MAEDecoder, MaskedViT

__all__ = [
    "GatherTable",
    "MAEDecoder",
    "MBTAttention",
    "MaskedViT",
    "MlpBlock",
    "MultiHeadAttention",
    "PatchEmbed",
    "PlainFusion",
    "PolarGrid",
    "PositionSegmentEmbedding",
    "TransformerBlock",
    "TransformerEncoder",
    "bev_to_polar",
    "no_masking",
    "num_kept",
    "per_sample_noise",
    "polar_to_bev",
    "random_masking",
    "restore_tokens",
    "sincos_1d",
    "sincos_2d",
    "stage_polar_grid",
]
