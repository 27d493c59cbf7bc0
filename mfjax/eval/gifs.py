"""GIFs of recorded closed-loop routes (host-side, matplotlib + Pillow).

`write_route_gif(path, recordings, slot, towns, world_config)` draws one
recorded route (slot `slot` of `evaluate(..., record=...)['recordings']`):

  * the top-down view (`mfjax.sim.render.TopDownView`) with the agent's
    waypoints (the model's prediction; the expert's plan for the expert);
  * for agents with a network: the camera as the network saw it (damaged),
    the LiDAR BEV histogram (red: below the height split, green: above), the
    predicted BEV map (other / road / lane marking), the predicted
    semantics (7 classes) and the predicted depth.

Frames stop one frame after the route ended.
"""

from __future__ import annotations

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mfjax.sim import infractions as inf_lib  # noqa: E402
from mfjax.sim.render import FrameGrabber, TopDownView, write_gif  # noqa: E402

# unlabeled, vehicle, road, red light, pedestrian, lane marking, sidewalk
SEMANTIC_COLOURS = np.array([[0, 0, 0], [0, 0, 142], [128, 64, 128], [250, 30, 30], [220, 20, 60], [157, 234, 50],
                             [244, 35, 232]], np.uint8)
BEV_COLOURS = np.array([[40, 40, 40], [128, 128, 128], [255, 255, 255]], np.uint8)  # other, road, lane marking


def lidar_rgb(bev: np.ndarray) -> np.ndarray:
  """[S, S, 2] histogram in [0, 1] -> [S, S, 3] uint8 (red below, green above the split)."""
  rgb = np.zeros(bev.shape[:2] + (3,), np.float32)
  rgb[..., 0], rgb[..., 1] = bev[..., 0], bev[..., 1]
  return (255 * np.clip(rgb * 3.0, 0, 1)).astype(np.uint8)


def frame_count(recordings: dict, slot: int) -> int:
  """Frames up to one past the route's end."""
  status = np.asarray(recordings["world"].infractions.status)[:, slot]
  ended = np.flatnonzero(status != inf_lib.RUNNING)
  return int(ended[0]) + 1 if len(ended) else len(status)


def write_route_gif(path: str, recordings: dict, slot: int, towns, world_config, title: str = "", fps: int = 4,
                    view_m: float = 40.0, blit: bool = True) -> int:
  """Writes the GIF of recorded slot `slot`; returns the number of frames.

  One figure and one set of artists serve every frame: the sensor panels'
  images and the top-down view's artists are updated in place, and only
  they are redrawn (`FrameGrabber`; `blit=False` redraws the whole figure
  for every frame, the same pixels, for comparisons).
  """
  outputs = recordings.get("outputs") or {}
  has_network = "image" in outputs

  def panel_images(t):
    return [outputs["image"][t, slot], lidar_rgb(outputs["lidar_bev"][t, slot]),
            BEV_COLOURS[outputs["bev"][t, slot].astype(int)],
            SEMANTIC_COLOURS[outputs["semantics"][t, slot].astype(int)], outputs["depth"][t, slot]]

  if has_network:
    fig = plt.figure(figsize=(12, 5.6), dpi=70)
    grid = fig.add_gridspec(3, 4)
    top = fig.add_subplot(grid[:, :2])
    names = ("camera (as seen)", "LiDAR BEV", "pred. BEV", "pred. semantics", "pred. depth")
    cells = (grid[0, 2:], grid[1, 2], grid[1, 3], grid[2, 2], grid[2, 3])
    artists = []
    for name, cell, image in zip(names, cells, panel_images(0)):
      ax = fig.add_subplot(cell)
      artists.append(ax.imshow(image, cmap="magma" if image.ndim == 2 else None, vmin=0,
                               vmax=1 if image.ndim == 2 else None, interpolation="nearest", aspect="auto"))
      ax.set_title(name, fontsize=8)
      ax.set_xticks([])
      ax.set_yticks([])
  else:
    fig, top = plt.subplots(figsize=(5.6, 5.6), dpi=70)
  view = TopDownView(top, towns, world_config, view_m)
  grabber = FrameGrabber(fig, view.dynamic + (artists if has_network else []), blit)
  frames = []
  try:
    for t in range(frame_count(recordings, slot)):
      world = jax.tree.map(lambda x: np.asarray(x[t, slot]), recordings["world"])
      waypoints = outputs["waypoints"][t, slot] if has_network else recordings["expert_waypoints"][t, slot]
      if has_network:
        for artist, image in zip(artists, panel_images(t)):
          artist.set_data(image)
      view.update(world, waypoints, title=f"{title}  t={float(world.time):.1f}s  v={float(world.ego.speed):.1f}m/s  "
                                          f"RC={float(world.progress.completion):.1f}%")
      frames.append(grabber.grab())
  finally:
    plt.close(fig)
  write_gif(path, frames, fps)
  return len(frames)
