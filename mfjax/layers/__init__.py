"""Reusable Flax layers of MaskFuser.

  random_masking, restore_tokens   MAE masking with restore ids (masking.py)
  MBTAttention                     monotonic-to-BEV translation early fusion (mbt.py)
  polar_to_bev, bev_to_polar       explicit polar-ray gathers (polar.py)
  PlainFusion                      TransFuser-style attention baseline (plain_fusion.py)
  GPTFusion, GPTBlock              TransFuser 2022's per-stage fusion transformer (gpt.py)
  MaskedSwin, window_partition     shifted-window late fusion over a token grid (swin.py)
  MaskedViT, MAEDecoder            masked shared encoder and the MAE decoder (vit.py)
  PatchEmbed, PositionSegmentEmbedding, sincos_2d   unified tokenization (tokens.py)
  TransformerBlock, TransformerEncoder, MultiHeadAttention   (attention.py)
"""

from mfjax.layers.attention import MlpBlock, MultiHeadAttention, TransformerBlock, TransformerEncoder
from mfjax.layers.gpt import GPTBlock, GPTFusion
from mfjax.layers.masking import no_masking, num_kept, per_sample_noise, random_masking, restore_tokens
from mfjax.layers.mbt import MBTAttention
from mfjax.layers.plain_fusion import PlainFusion
from mfjax.layers.polar import GatherTable, PolarGrid, bev_to_polar, polar_to_bev, stage_polar_grid
from mfjax.layers.swin import MaskedSwin, SwinBlock, WindowAttention, window_partition
from mfjax.layers.tokens import PatchEmbed, PositionSegmentEmbedding, sincos_1d, sincos_2d
from mfjax.layers.vit import MAEDecoder, MaskedViT

__all__ = [
    "GPTBlock",
    "GPTFusion",
    "GatherTable",
    "MAEDecoder",
    "MBTAttention",
    "MaskedSwin",
    "MaskedViT",
    "MlpBlock",
    "MultiHeadAttention",
    "PatchEmbed",
    "PlainFusion",
    "PolarGrid",
    "PositionSegmentEmbedding",
    "SwinBlock",
    "TransformerBlock",
    "TransformerEncoder",
    "WindowAttention",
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
    "window_partition",
]
