"""mfjax: MaskFuser in JAX/Flax, with a pure-JAX driving world and sensors.

Subpackages:
  configs   the one config tree (network, training, world, controller) and the paper / cpu / tiny presets
  geometry  camera rig and BEV grid geometry (frames, azimuths, ranges)
  layers    reusable Flax layers: attention, masking, polar gathers, MBT, ViT
  models    the MaskFuser network, its CNN trunks and heads
  losses    every training loss term (objective: model + losses in one function)
  sim       the driving world as a brax env: towns, traffic, infractions, expert
  sensors   camera, LiDAR and perception labels rendered from the world
  train     train state, optimizer, data-parallel update, rollouts, checkpoints
  control   TransFuser's PID controller
  eval      leaderboard driving-score formulas
  viz       pictures of the model's geometry and masking

Modules: exceptions (every error a user can cause; standard library only), errors
(one-line reporting of them for commands), checkpoints, integrity.
"""

__version__ = "0.1.0"

from mfjax import quiet_imports as _quiet_imports

_quiet_imports.install()  # no "Failed to import warp" lines from brax's optional backend
