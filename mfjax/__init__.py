"""mfjax: MaskFuser in JAX/Flax.

Subpackages:
  configs   frozen config dataclasses and the paper / cpu / tiny presets
  geometry  camera rig and BEV grid geometry (frames, azimuths, ranges)
  layers    reusable Flax layers: attention, masking, polar gathers, MBT, ViT
  models    the MaskFuser network, its CNN trunks and heads
  losses    every training loss term
"""

__version__ = "0.1.0"
