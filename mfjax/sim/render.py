"""Top-down matplotlib rendering of a world state, and GIFs of rollouts (host-side, numpy).

`render_state(towns, world, config)` draws the ground map (other / road /
sidewalk / lane marking), buildings and walls, the stop lines coloured by
their light, the route and its target point, NPC vehicles (blue),
pedestrians (orange) and the ego (red), optionally with the expert's
waypoints. `view_m` crops a square around the ego. `TopDownView` is the same
drawing kept on one axes and moved from state to state (for frames of a
GIF). `FrameGrabber` reads a figure's pixels frame after frame, redrawing
only the artists that change (matplotlib's blitting). `save_gif` writes a
list of states (one env, unbatched, numpy or jax leaves) to a GIF with Pillow.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axis import Axis  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.text import Text  # noqa: E402

from mfjax.sim import lights as lights_lib  # noqa: E402
from mfjax.configs.world import WorldConfig  # noqa: E402
from mfjax.sim.town import Town  # noqa: E402
from mfjax.sim.world import WorldState  # noqa: E402

GROUND_COLOURS = matplotlib.colors.ListedColormap(["#41603f", "#4a4a4a", "#a9a9a9", "#f2f2f2"])
LIGHT_COLOURS = {lights_lib.GREEN: "#2ecc40", lights_lib.YELLOW: "#ffdc00", lights_lib.RED: "#ff4136"}


_light_states = jax.jit(lights_lib.light_state, static_argnums=(3,))  # one compile instead of many eager ops


def _corners(center, yaw, half) -> np.ndarray:
  """[J, 4, 2] corners of boxes (center [J, 2], yaw [J], half [J, 2])."""
  signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)
  local = signs[None] * half[:, None, :]
  c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
  return center[:, None] + np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1)


class TopDownView:
  """The top-down view of one env on a matplotlib axes, redrawn in place frame after frame.

  `update(world, waypoints, title)` moves every artist to the new state (the
  ground crop, buildings and walls, stop lines coloured by their light, the
  route and its target point, NPC vehicles in blue, pedestrians in orange, the
  ego in red, the waypoints in white) instead of clearing the axes and
  building new artists: a GIF of a route keeps one figure and one set of
  artists. World frame, metres; `view_m` crops a square of +-view_m around
  the ego (None: the whole town).
  """

  def __init__(self, ax, towns: Town, config: WorldConfig, view_m: float | None = 60.0):
    self.ax, self.towns, self.config, self.view_m = ax, towns, config, view_m
    self._town = self._route = None
    # Draw order as matplotlib sorts it (zorder, then insertion): ground, statics, vehicles,
    # pedestrians, ego; then stop lines, route, target point, waypoints.
    self.ground = ax.imshow(np.zeros((1, 1)), origin="lower", cmap=GROUND_COLOURS, vmin=0, vmax=3,
                            interpolation="nearest")
    self.statics = ax.add_collection(PolyCollection([]))
    self.vehicles = ax.add_collection(PolyCollection([], facecolors="#1f6fd1", edgecolors="k", linewidths=0.5))
    self.pedestrians = ax.add_collection(PolyCollection([], facecolors="#ff851b"))
    self.ego = ax.add_collection(PolyCollection([], facecolors="#e8112d", edgecolors="w", linewidths=0.8))
    self.stop_lines = ax.add_collection(LineCollection([], linewidths=2.5, zorder=2))
    (self.route,) = ax.plot([], [], color="#00bcd4", lw=1.0, alpha=0.8)
    (self.target,) = ax.plot([], [], "o", color="#e040fb", ms=5)
    (self.waypoints,) = ax.plot([], [], "w.", ms=6)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])

  @property
  def dynamic(self) -> list:
    """The artists `update` changes, the axes title included (for `FrameGrabber`)."""
    return [self.ground, self.statics, self.vehicles, self.pedestrians, self.ego, self.stop_lines, self.route,
            self.target, self.waypoints, self.ax.title]

  def _set_town(self, k: int) -> None:
    towns = self.towns
    raster = np.asarray(towns.raster[k])
    statics = jax.tree.map(lambda x: np.asarray(x[k]), towns.statics)
    valid = statics.valid
    self.statics.set_verts(_corners(statics.center[valid], statics.yaw[valid], statics.half_extent[valid]))
    self.statics.set_facecolor(np.where(statics.kind[valid, None] == 0, [[0.55, 0.27, 0.2, 1]], [[0.1, 0.1, 0.1, 1]]))
    lights = jax.tree.map(lambda x: np.asarray(x[k]), towns.lights)
    self._light_ids = np.flatnonzero(lights.valid)
    d = np.stack([-np.sin(lights.direction), np.cos(lights.direction)], -1) * lights.half_width[:, None]
    p = lights.position[:, :2]
    self.stop_lines.set_segments(np.stack([p - d, p + d], 1)[self._light_ids])
    self._raster, self._origin, self._town = raster, np.asarray(towns.origin[k]), k

  def update(self, world: WorldState, waypoints: np.ndarray | None = None, title: str | None = None) -> None:
    """Moves the artists to `world` (one env's unbatched state; numpy or jax leaves)."""
    world = jax.tree.map(np.asarray, world)
    config, towns, view_m = self.config, self.towns, self.view_m
    k, r = int(world.town), int(world.route)
    if k != self._town:
      self._set_town(k)
      self._route = None
    if r != self._route:
      n = int(towns.routes.num_points[k, r])
      route = np.asarray(towns.routes.points[k, r, :n])
      self.route.set_data(route[:, 0], route[:, 1])
      self._route = r
    raster, origin, res = self._raster, self._origin, config.raster_resolution_m
    ego_pos = world.ego.position
    if view_m is not None:
      lo = np.floor((ego_pos - view_m - origin) / res).astype(int).clip(0)
      hi = np.ceil((ego_pos + view_m - origin) / res).astype(int)
      hi = np.minimum(hi, [raster.shape[1], raster.shape[0]])
      crop = raster[lo[1]:hi[1], lo[0]:hi[0]]
      extent = [origin[0] + lo[0] * res, origin[0] + hi[0] * res, origin[1] + lo[1] * res, origin[1] + hi[1] * res]
    else:
      crop = raster
      extent = [origin[0], origin[0] + raster.shape[1] * res, origin[1], origin[1] + raster.shape[0] * res]
    self.ground.set_data(crop)
    self.ground.set_extent(extent)
    states = np.asarray(_light_states(towns, k, world.time + world.clock_offset, config))
    self.stop_lines.set_color([LIGHT_COLOURS[int(s)] for s in states[self._light_ids]])
    self.target.set_data(*([v] for v in world.progress.target_point))
    veh = world.vehicles
    self.vehicles.set_verts(_corners(veh.position[veh.valid], veh.yaw[veh.valid],
                                     0.5 * np.stack([veh.length, veh.width], -1)[veh.valid]))
    peds = world.pedestrians
    half = np.full((int(peds.valid.sum()), 2), 0.5 * config.traffic.pedestrian_size_m)
    self.pedestrians.set_verts(_corners(peds.position[peds.valid], peds.yaw[peds.valid], half))
    ego_center = ego_pos + config.ego.rear_axle_to_center_m * np.array([np.cos(world.ego.yaw), np.sin(world.ego.yaw)])
    ego_half = np.array([[0.5 * config.ego.length_m, 0.5 * config.ego.width_m]])
    self.ego.set_verts(_corners(ego_center[None], np.array([world.ego.yaw]), ego_half))
    if waypoints is not None:
      c, s = np.cos(world.ego.yaw), np.sin(world.ego.yaw)
      wp = ego_pos + np.asarray(waypoints) @ np.array([[c, s], [-s, c]])
      self.waypoints.set_data(wp[:, 0], wp[:, 1])
    else:
      self.waypoints.set_data([], [])
    if view_m is not None:
      # The centre on a grid of 2^-20 m, so that both limits are exact in float64 and the span is 2 view_m to the
      # bit: the equal-aspect axes then keeps its box from frame to frame (float32 limits moved it by ~1e-8).
      centre = np.round(np.asarray(ego_pos, np.float64) * 2.0**20) / 2.0**20
      self.ax.set_xlim(centre[0] - view_m, centre[0] + view_m)
      self.ax.set_ylim(centre[1] - view_m, centre[1] + view_m)
    else:
      self.ax.set_xlim(extent[0], extent[1])
      self.ax.set_ylim(extent[2], extent[3])
    self.ax.set_title(title or f"town {k} route {r}  t={float(world.time):.1f}s  v={float(world.ego.speed):.1f}m/s  "
                      f"RC={float(world.progress.completion):.1f}%", fontsize=8)


def render_state(towns: Town, world: WorldState, config: WorldConfig, ax=None, view_m: float | None = 60.0,
                 waypoints: np.ndarray | None = None, title: str | None = None):
  """Draws one env's state on `ax` (a new 6 x 6 inch figure when None); returns the figure (see `TopDownView`)."""
  if ax is None:
    _, ax = plt.subplots(figsize=(6, 6))
  TopDownView(ax, towns, config, view_m).update(world, waypoints, title)
  return ax.figure


def figure_to_array(fig) -> np.ndarray:
  """[H, W, 3] uint8 RGB pixels of a drawn figure."""
  fig.canvas.draw()
  return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


class FrameGrabber:
  """[H, W, 3] uint8 pixels of a figure drawn frame after frame, redrawing only what changes (blitting).

  `dynamic` are the artists that may change between frames. The rest of the
  figure (its background, the axes' backgrounds, titles and labels not in
  `dynamic`) is drawn once and restored for each frame; then, axes by
  axes, every child of an axes holding a dynamic artist that is not its
  background patch, its `Axis` or a static text is drawn, in matplotlib's
  order (zorder, then insertion): the dynamic artists and what lies above
  them, such as the spines. Static artists must not overlap the dynamic
  ones (axes without ticks, titles outside the axes), and must not change.
  The figure is drawn in full again whenever an axes' position moves (a
  fixed aspect with new limits of another shape).

  The frames are the full redraws' pixel for pixel (`tests/sim/test_render.py`).
  `blit=False` redraws the whole figure for every frame instead (`figure_to_array`;
  for comparisons).
  """

  def __init__(self, fig, dynamic, blit: bool = True):
    self.fig, self.blit, self._background, self._positions = fig, blit, None, None
    self._axes, self._layers = [], []
    if not blit:
      return
    dynamic = list(dynamic)
    self._axes = [ax for ax in fig.axes if any(a.axes is ax for a in dynamic)]
    for ax in self._axes:
      children = [a for a in ax.get_children() if a is not ax.patch and not isinstance(a, Axis)
                  and (not isinstance(a, Text) or any(a is d for d in dynamic))]
      order = sorted(range(len(children)), key=lambda i: children[i].get_zorder())  # stable: insertion order
      self._layers.append((ax, [children[i] for i in order]))
      for artist in children:
        artist.set_animated(True)  # skipped by the full draw of the background

  def grab(self) -> np.ndarray:
    """[H, W, 3] uint8 RGB pixels of the figure as it is now."""
    if not self.blit:
      return figure_to_array(self.fig)
    canvas = self.fig.canvas
    for ax in self._axes:
      ax.apply_aspect()
    positions = [ax.get_position().bounds for ax in self._axes]
    if self._background is None or positions != self._positions:
      canvas.draw()
      self._background, self._positions = canvas.copy_from_bbox(self.fig.bbox), positions
    else:
      canvas.restore_region(self._background)
    for ax, artists in self._layers:
      for artist in artists:
        ax.draw_artist(artist)
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def write_gif(path: str, frames: Sequence[np.ndarray], fps: float) -> None:
  """Writes [H, W, 3] uint8 RGB frames as a looping GIF, `fps` frames per second.

  Each frame gets its own 256-colour palette from Pillow's fast octree
  quantiser, without dithering: about 5x faster to encode than the
  median-cut default (imageio's) on figure frames, and smaller files.
  """
  from PIL import Image

  images = [Image.fromarray(np.asarray(f)).quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
            for f in frames]
  images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)


def save_gif(path: str, towns: Town, worlds: Sequence[WorldState], config: WorldConfig, waypoints=None,
             view_m: float = 50.0, fps: int = 10) -> None:
  """Renders each state of `worlds` (one env) and writes a GIF to `path`."""
  fig, ax = plt.subplots(figsize=(5, 5), dpi=80)
  view = TopDownView(ax, towns, config, view_m)
  grabber, frames = FrameGrabber(fig, view.dynamic), []
  try:
    for i, world in enumerate(worlds):
      view.update(world, None if waypoints is None else waypoints[i])
      frames.append(grabber.grab())
  finally:
    plt.close(fig)
  write_gif(path, frames, fps)


def unstack(tree, stride: int = 1) -> list:
  """A pytree with a leading time axis -> the list of its slices every `stride` steps."""
  length = jax.tree.leaves(tree)[0].shape[0]
  return [jax.tree.map(lambda x: np.asarray(x[i]), tree) for i in range(0, length, stride)]


def expert_drive(world: WorldConfig | str = "cpu", steps: int = 600, stride: int = 5, seed: int = 0, split: str = "eval"):
  """(env, worlds, waypoints): the expert driving one env for `steps` steps (one jitted lax.scan), every `stride`-th state.

  `world` is a WorldConfig or a world preset name. `worlds` is a list of unbatched WorldStates (numpy leaves), `waypoints` [len(worlds), W, 2] the expert's plan
  in the ego frame at those states.
  """
  from mfjax.sim.env import DrivingEnv  # imported here: env imports this package's modules

  env = DrivingEnv(world, split=split)

  def body(state, _):
    state = env.step(state, state.info["expert_action"])
    return state, (state.pipeline_state, state.info["expert_waypoints"])

  @jax.jit
  def run(rng):
    state = env.reset(rng)
    return jax.lax.scan(body, state, None, length=steps)[1]

  worlds, waypoints = run(jax.random.PRNGKey(seed))
  return env, unstack(worlds, stride), np.asarray(waypoints)[::stride]


def expert_rollout_gif(path: str, world: WorldConfig | str = "cpu", steps: int = 600, stride: int = 5, seed: int = 0,
                       split: str = "eval") -> None:
  """Drives the expert for `steps` steps in one env (`expert_drive`) and writes every `stride`-th frame."""
  env, worlds, waypoints = expert_drive(world, steps, stride, seed, split)
  save_gif(path, env.towns, worlds, env.config, waypoints=waypoints)
