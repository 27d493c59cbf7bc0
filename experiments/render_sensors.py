"""Writes PNGs of every sensor side by side: camera, depth, semantics, LiDAR BEV and BEV labels.

    nice -n 10 python -m experiments.render_sensors --out /tmp/sensors           # a few states x weathers
    nice -n 10 python -m experiments.render_sensors --sample docs/sensors_sample.png
    nice -n 10 python -m experiments.render_sensors --config paper --world cpu --set camera.camera_fov_deg=70.0

Each row of a figure is one (state, weather/daylight): the camera image, its
depth (log scale) and semantic labels (paper colours), the LiDAR BEV
histogram (below / above the split as red / green, brightened and, on
big grids, thickened for display), and the BEV map with the CenterNet heatmap on top. States are reset envs
of the sim, stepped with the expert for a few seconds. `--config` sets the
sensors (camera and LiDAR sizes), `--world` the world preset the states come
from (default tiny, whatever the config's own world), `--set` any field.
"""

from __future__ import annotations

import argparse
import os

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mfjax.configs import get_config  # noqa: E402
from mfjax.sensors import conditions as conditions_lib  # noqa: E402
from mfjax.sensors.from_world import ground_map, scene_from_world  # noqa: E402
from mfjax.sensors.observe import SensorConfig, render_frame  # noqa: E402
from mfjax.sim import DrivingEnv  # noqa: E402

from . import config_flags  # noqa: E402

# The paper's legend colours (RGB / 255): none, vehicle, road, red light, pedestrian, road line, sidewalk.
SEMANTIC_COLOURS = np.array([[0, 0, 0], [0, 0, 255], [128, 64, 128], [255, 0, 0], [0, 255, 0], [157, 234, 50],
                             [255, 255, 255]], np.float32) / 255.0
BEV_COLOURS = np.array([[0.15, 0.15, 0.15], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0]], np.float32)

DEFAULT_CONDITIONS = (("clear", "noon"), ("hard_rain", "afternoon"), ("fog", "morning"), ("cloudy", "dusk"),
                      ("clear", "night"))


def rollout_states(env: DrivingEnv, seeds, seconds: float):
  """One world state per seed: reset, then `seconds` of the expert driving."""
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  states = []
  for seed in seeds:
    state = reset(jax.random.PRNGKey(seed))
    for _ in range(int(seconds / env.config.dt)):
      state = step(state, state.info["expert_action"])
    states.append(state.pipeline_state)
  return states


def frame_panels(frame, config) -> list[tuple[str, np.ndarray]]:
  """(title, RGB image) panels of one `SensorFrame` (numpy leaves)."""
  depth = np.log1p(np.minimum(frame.depth, config.loss.depth_max)) / np.log1p(config.loss.depth_max)
  bev = np.zeros(frame.lidar_bev.shape[:2] + (3,), np.float32)
  bev[..., 0], bev[..., 1] = frame.lidar_bev[..., 0], frame.lidar_bev[..., 1]
  grow = max(frame.lidar_bev.shape[0] // 128, 1)  # display only: thicken points on big grids
  if grow > 1:
    padded = np.pad(bev, ((grow, grow), (grow, grow), (0, 0)))
    size = bev.shape[0]
    bev = np.max([padded[grow + i:grow + i + size, grow + j:grow + j + size] for i in (-grow, 0, grow)
                  for j in (-grow, 0, grow)], axis=0)
  bev = np.minimum(3.0 * bev, 1.0)
  labels = BEV_COLOURS[frame.bev].copy()
  labels[..., 0] = np.maximum(labels[..., 0], frame.heatmap)
  labels[..., 1:] *= (1.0 - frame.heatmap[..., None])
  return [("camera", frame.image), ("depth (log, 50 m)", plt.cm.viridis(1.0 - depth)[..., :3]),
          ("semantics", SEMANTIC_COLOURS[frame.semantics]), ("LiDAR BEV", bev), ("BEV map + heatmap", labels)]


def render_figure(path: str, rows, config, dpi: int = 100) -> None:
  """rows: list of (label, SensorFrame). Camera-like panels are wide; BEV panels square."""
  widths = [4.0, 2.0, 2.0, 1.0, 1.0]
  fig, axes = plt.subplots(len(rows), 5, figsize=(sum(widths) * 1.25, 1.2 * len(rows)), dpi=dpi,
                           gridspec_kw={"width_ratios": widths}, squeeze=False)
  for r, (label, frame) in enumerate(rows):
    for c, (title, image) in enumerate(frame_panels(frame, config)):
      ax = axes[r, c]
      ax.imshow(np.clip(image, 0, 1), interpolation="nearest", aspect="auto" if c < 3 else "equal")
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0:
        ax.set_title(title, fontsize=8)
    axes[r, 0].set_ylabel(label, fontsize=7)
  fig.tight_layout(pad=0.3)
  fig.savefig(path)
  plt.close(fig)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "cpu", " (camera / LiDAR sizes)")
  config_flags.add_world(parser, "tiny", " the states come from")
  config_flags.add_set(parser, "world.traffic.num_vehicles=2 lidar.bev_size=64")
  parser.add_argument("--out", default="/tmp/mfjax_sensors")
  parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
  parser.add_argument("--seconds", type=float, default=3.0, help="expert driving before each snapshot")
  parser.add_argument("--sample", default=None, help="write one small sample figure to this path instead")
  args = parser.parse_args(argv)

  config = get_config(args.config, overrides=args.set, world=args.world)
  sensors = SensorConfig(config)
  env = DrivingEnv(config.world, split="all", compute_expert=True)
  ground = ground_map(env.towns, env.config)
  render = jax.jit(lambda world, cond, rng: render_frame(scene_from_world(world, env.towns, env.config), ground, cond,
                                                          rng, sensors))
  seeds = args.seeds[:2] if args.sample else args.seeds
  states = rollout_states(env, seeds, args.seconds)
  if args.sample:
    picks = [(0, ("clear", "noon")), (1, ("hard_rain", "afternoon")), (0, ("fog", "morning")), (1, ("clear", "night"))]
    rows = []
    for i, (w, d) in picks:
      frame = jax.tree.map(np.asarray, render(states[i], conditions_lib.make_conditions(w, d), jax.random.PRNGKey(i)))
      rows.append((f"{w}\n{d}", frame))
    render_figure(args.sample, rows, config, dpi=80)
    print(f"wrote {args.sample} ({os.path.getsize(args.sample) / 1024:.0f} KB)")
    return
  os.makedirs(args.out, exist_ok=True)
  for i, world in enumerate(states):
    rows = []
    for w, d in DEFAULT_CONDITIONS:
      frame = jax.tree.map(np.asarray, render(world, conditions_lib.make_conditions(w, d), jax.random.PRNGKey(i)))
      rows.append((f"{w}\n{d}", frame))
    path = os.path.join(args.out, f"state{i}.png")
    render_figure(path, rows, config)
    print(f"wrote {path}")


if __name__ == "__main__":
  main()
