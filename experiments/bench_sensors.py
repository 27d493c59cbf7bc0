"""Sensor throughput benchmark (not a test): frames/s of camera + labels + LiDAR + BEV labels.

    nice -n 10 python -m experiments.bench_sensors                  # cpu config, batch 1 / 16 / 64, + paper
    nice -n 10 python -m experiments.bench_sensors --batch 64 --parts
    nice -n 10 python -m experiments.bench_sensors --devices 2      # the batch split over both cores
    nice -n 10 python -m experiments.bench_sensors --config tiny --world cpu --paper-batch

Scenes come from the real sim (`scene_from_world` on freshly reset envs of
each config's world, or of `--world`), with a random weather/light preset per env.
`--set` applies to every config (the cpu one and the paper one).
Each measurement compiles once, then times `--repeats` runs of a jitted
`lax.scan` over `--frames / batch` steps and reports the median. Every step
moves each scene by a random sub-centimetre offset and draws fresh noise keys
(so XLA cannot hoist loop-invariant work out of the scan), and every output
is reduced into the scan carry (so nothing is dead-code eliminated). Memory: the compiled executable's temp + output
bytes (memory_analysis) and the process's peak RSS so far.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time


def _devices_flag(argv) -> int:
  """--devices N must be known before jax is imported (it sets XLA's host device count)."""
  for i, arg in enumerate(argv):
    if arg == "--devices" and i + 1 < len(argv):
      return int(argv[i + 1])
    if arg.startswith("--devices="):
      return int(arg.split("=", 1)[1])
  return 1


if __name__ == "__main__" and _devices_flag(sys.argv) > 1:
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                             f" --xla_force_host_platform_device_count={_devices_flag(sys.argv)}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mfjax.configs import get_config  # noqa: E402
from mfjax.sensors import conditions as conditions_lib  # noqa: E402
from mfjax.sensors.bev_labels import bev_semantic_map, vehicle_targets  # noqa: E402
from mfjax.sensors.camera import downsample_labels, render_camera, scene_primitives  # noqa: E402
from mfjax.sensors.from_world import ground_map, scene_from_world  # noqa: E402
from mfjax.sensors.lidar import lidar_bev, scan_lidar  # noqa: E402
from mfjax.sensors.observe import SensorConfig, render_frame  # noqa: E402
from mfjax.sim import build_towns, reset_world  # noqa: E402

from . import config_flags  # noqa: E402


def _checksum(tree) -> jax.Array:
  return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(tree))


def make_parts(sensors: SensorConfig, ground):
  """Per-frame functions (scene, conditions, rng) -> outputs, for the time breakdown."""
  config = sensors.config

  def camera_image(scene, cond, rng):
    return render_camera(scene, ground, cond, rng, config.camera, sensors.camera_max_hits).image

  def camera_labels(scene, cond, rng):
    frame = render_camera(scene, ground, cond, rng, config.camera, sensors.camera_max_hits)
    return frame.image, downsample_labels(frame.depth, frame.semantics, config.model.perception_stride)

  def lidar(scene, cond, rng):
    scan = scan_lidar(scene, ground, rng, config.lidar, sensors.lidar_scan, scene_primitives(scene))
    return scan, lidar_bev(scan, config.lidar)

  def bev_labels(scene, cond, rng):
    size = config.model.bev_label_size
    return bev_semantic_map(scene, ground, config.lidar, size, sensors.bev_max_samples), vehicle_targets(
        scene, config.lidar, size, config.model.num_yaw_bins)

  def full(scene, cond, rng):
    return render_frame(scene, ground, cond, rng, sensors)

  return {"camera (image only)": camera_image, "camera + depth/semantic labels": camera_labels,
          "lidar (scan + histogram)": lidar, "bev labels (map + centernet)": bev_labels, "full frame": full}


def jitter(scene, key):
  """The scene moved by a random sub-centimetre offset, so that no work is loop-invariant (XLA would hoist it)."""
  d = 0.01 * jax.random.uniform(key, (2,))  # [2] m

  def shift(xy):
    return xy + jnp.reshape(d, (1,) * (xy.ndim - 1) + (2,))

  return scene.replace(
      vehicles=scene.vehicles.replace(center=shift(scene.vehicles.center)),
      obstacles=scene.obstacles.replace(center=shift(scene.obstacles.center)),
      cylinders=scene.cylinders.replace(center=shift(scene.cylinders.center)),
      lights=scene.lights.replace(position=shift(scene.lights.position)),
      ego_position=scene.ego_position + d)


def time_fn(fn, scenes, conds, steps: int, repeats: int) -> tuple[float, dict]:
  """Median seconds per frame (per env) and memory stats of `fn` vmapped over the batch.

  With several devices (--devices), the batch is split over them with shard_map (one XLA:CPU
  device per core runs its share on its own thread).
  """
  batch = jax.tree.leaves(scenes)[0].shape[0]
  devices = jax.devices()
  shards = len(devices) if batch % len(devices) == 0 else 1

  def run_local(scenes, conds, key):
    local = jax.tree.leaves(scenes)[0].shape[0]
    if shards > 1:
      key = jax.random.fold_in(key, jax.lax.axis_index("batch"))

    def body(carry, k):
      keys = jax.random.split(k, local)
      out = jax.vmap(lambda s, c, r: fn(jitter(s, r), c, r))(scenes, conds, keys)
      return carry + _checksum(out), None

    total, _ = jax.lax.scan(body, jnp.zeros(()), jax.random.split(key, steps))
    return jax.lax.psum(total, "batch") if shards > 1 else total

  if shards > 1:
    mesh = jax.sharding.Mesh(np.array(devices[:shards]), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    run = jax.shard_map(run_local, mesh=mesh, in_specs=(spec, spec, jax.sharding.PartitionSpec()),
                        out_specs=jax.sharding.PartitionSpec(), check_vma=False)
    put = jax.sharding.NamedSharding(mesh, spec)
    scenes, conds = jax.device_put((scenes, conds), put)
  else:
    run = run_local
  compiled = jax.jit(run).lower(scenes, conds, jax.random.PRNGKey(0)).compile()
  memory = compiled.memory_analysis()
  compiled(scenes, conds, jax.random.PRNGKey(1)).block_until_ready()  # warm-up
  times, cpu_times = [], []
  for r in range(repeats):
    start, cpu_start = time.perf_counter(), time.process_time()
    compiled(scenes, conds, jax.random.PRNGKey(2 + r)).block_until_ready()
    times.append(time.perf_counter() - start)
    cpu_times.append(time.process_time() - cpu_start)
  per_frame = statistics.median(times) / (steps * batch)
  stats = {"cpu_s_per_frame": statistics.median(cpu_times) / (steps * batch), "temp_mb": getattr(memory, "temp_size_in_bytes", 0) / 2**20 if memory else float("nan"),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
  return per_frame, stats


def make_batch(config, batch: int, seed: int = 0):
  """Sensors of `config` and `batch` fresh scenes of its world: (sensors, ground, scenes, conditions, (towns, worlds, world))."""
  world_config = config.world
  towns = build_towns(world_config)
  keys = jax.random.split(jax.random.PRNGKey(seed), batch)
  choices = jnp.arange(world_config.num_towns, dtype=jnp.int32)
  worlds = jax.jit(jax.vmap(lambda k: reset_world(towns, k, world_config, choices)))(keys)
  # Step the traffic a little so vehicles are spread along lanes (reset state is enough for sensors).
  scenes = jax.jit(jax.vmap(lambda w: scene_from_world(w, towns, world_config)))(worlds)
  index = jax.random.randint(jax.random.PRNGKey(seed + 1), (batch,), 0, conditions_lib.NUM_CONDITIONS)
  conds = jax.vmap(conditions_lib.select_conditions)(index)
  sensors = SensorConfig(config)
  return sensors, ground_map(towns, world_config), scenes, conds, (towns, worlds, world_config)


def bench_adapter(towns, worlds, world_config, steps: int, repeats: int) -> float:
  batch = worlds.town.shape[0]

  def run(worlds):
    def body(carry, i):
      w = worlds.replace(time=worlds.time + 0.05 * i, ego=worlds.ego.replace(position=worlds.ego.position + 0.01 * i))
      scenes = jax.vmap(lambda x: scene_from_world(x, towns, world_config))(w)
      return carry + _checksum(scenes), None

    return jax.lax.scan(body, jnp.zeros(()), jnp.arange(steps, dtype=jnp.float32))[0]

  compiled = jax.jit(run).lower(worlds).compile()
  compiled(worlds).block_until_ready()
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    compiled(worlds).block_until_ready()
    times.append(time.perf_counter() - start)
  return statistics.median(times) / (steps * batch)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "cpu")
  config_flags.add_world(parser, None)
  config_flags.add_set(parser, "camera.height=32", "overrides of every config")
  parser.add_argument("--batch", type=int, nargs="+", default=[1, 16, 64])
  parser.add_argument("--frames", type=int, default=256, help="frames per measurement (steps = frames / batch)")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--parts", action="store_true", help="time breakdown at the largest batch")
  parser.add_argument("--paper-batch", type=int, nargs="*", default=[1, 8], help="paper-resolution batches; none to skip")
  parser.add_argument("--devices", type=int, default=1, help="XLA:CPU devices to split the batch over (one per core)")
  args = parser.parse_args(argv)
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {len(jax.devices())} device(s), {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.1f}")

  config = get_config(args.config, overrides=args.set, world=args.world)
  paper = get_config("paper", overrides=args.set, world=args.world) if args.paper_batch else None
  runs = [(config, b) for b in args.batch] + [(paper, b) for b in (args.paper_batch or [])]
  for run_config, batch in runs:
    preset = run_config.name
    sensors, ground, scenes, conds, _ = make_batch(run_config, batch)
    steps = max(args.frames // batch, 2)
    per_frame, stats = time_fn(make_parts(sensors, ground)["full frame"], scenes, conds, steps, args.repeats)
    cam = sensors.config.camera
    scan = sensors.lidar_scan
    print(f"[{preset}] batch {batch:3d}: {1.0 / per_frame:8.1f} frames/s  ({per_frame * 1e3:.3f} ms/frame; camera "
          f"{cam.height}x{cam.width}, lidar {scan.beams}x{scan.azimuth_steps} rays, BEV {sensors.config.lidar.bev_size}, "
          f"labels {sensors.config.model.bev_label_size}; temp {stats['temp_mb']:.0f} MB, peak RSS {stats['peak_rss_mb']:.0f} MB)")

  if args.parts:
    batch = max(args.batch)
    sensors, ground, scenes, conds, (towns, worlds, world_config) = make_batch(config, batch)
    steps = max(args.frames // batch, 2)
    print(f"[{config.name}] breakdown at batch {batch} (ms per frame):")
    print(f"  {'adapter (scene_from_world)':34s} {bench_adapter(towns, worlds, world_config, steps, args.repeats) * 1e3:.3f}")
    for name, fn in make_parts(sensors, ground).items():
      per_frame, stats = time_fn(fn, scenes, conds, steps, args.repeats)
      print(f"  {name:34s} {per_frame * 1e3:.3f}   (cpu {stats['cpu_s_per_frame'] * 1e3:.3f} ms; temp {stats['temp_mb']:.0f} MB)")


if __name__ == "__main__":
  main()
