"""Benchmark (not a test): GIF frames, drawn (matplotlib) and encoded (Pillow's quantisers).

    python -m experiments.bench_gif                 # 76 frames of 840 x 392, 3 repeats
    python -m experiments.bench_gif --frames 200 --repeats 5
    python -m experiments.bench_gif --draw          # also: frames of an expert drive, drawn three ways, and as a route GIF

`--draw` drives the expert in the `cpu` world for 300 steps (one jitted
scan) and draws every 4th state's top-down view (392 x 392 px) three ways:
with one `mfjax.sim.render.TopDownView` updated in place and read with a
`mfjax.sim.render.FrameGrabber` (only the view's artists redrawn), the same
view with the whole figure redrawn each frame, and, as frames were drawn
before the view kept its artists, with the axes cleared, a new view built
and one Line2D per stop line for every frame. It prints the median
milliseconds per frame (wall and process CPU) and the share of pixels on
which each differs from the first. Then it writes that drive as a
closed-loop route GIF (`mfjax.eval.gifs.write_route_gif`: the top-down
view beside five sensor and prediction panels, 840 x 392 px; random
panel contents), blitted and with the figure redrawn for every frame.

`mfjax.sim.render.write_gif` gives every frame a 256-colour palette from
Pillow's fast octree quantiser without dithering. This times it against
Pillow's median-cut quantiser with Floyd-Steinberg dithering (what
`Image.convert('P', palette=ADAPTIVE)`-style GIF writers such as imageio's
do), on frames made like the closed-loop GIFs' (flat panels, a smooth
gradient, a noisy camera-like panel), and prints the median seconds and the
file sizes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
from PIL import Image

from mfjax.sim.render import write_gif


def synthetic_frames(count: int, height: int = 392, width: int = 840, seed: int = 0) -> list[np.ndarray]:
  rng = np.random.default_rng(seed)
  frames = []
  for _ in range(count):
    frame = np.full((height, width, 3), 255, np.uint8)
    frame[40:300, 20:400] = rng.integers(0, 255, (260, 380, 3), dtype=np.uint8) // 64 * 64  # a blocky top view
    frame[:, width // 2:] = np.linspace(0, 255, width - width // 2, dtype=np.float32)[None, :, None].astype(np.uint8)
    frame[20:120, width // 2 + 10:width - 10] = rng.integers(0, 255, (100, width // 2 - 20, 3), dtype=np.uint8)  # camera
    frames.append(frame)
  return frames


def median_cut_gif(path: str, frames, fps: float) -> None:
  images = [Image.fromarray(f).quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.FLOYDSTEINBERG)
            for f in frames]
  images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)


def draw_frames(repeats: int) -> None:
  """Median ms per top-down frame: blitted, one view redrawn in full, cleared axes and a new view per frame."""
  import matplotlib.pyplot as plt

  from mfjax.sim.render import FrameGrabber, TopDownView, expert_drive, figure_to_array

  env, worlds, waypoints = expert_drive("cpu", steps=300, stride=4)

  def blitted(fig, ax):
    view = TopDownView(ax, env.towns, env.config, 40.0)
    grabber = FrameGrabber(fig, view.dynamic)
    for world, wp in zip(worlds, waypoints):
      view.update(world, wp)
      yield grabber.grab()

  def in_place(fig, ax):
    view = TopDownView(ax, env.towns, env.config, 40.0)
    for world, wp in zip(worlds, waypoints):
      view.update(world, wp)
      yield figure_to_array(fig)

  def rebuilt(fig, ax):
    for world, wp in zip(worlds, waypoints):
      ax.cla()
      view = TopDownView(ax, env.towns, env.config, 40.0)
      view.update(world, wp)
      # As frames were drawn before: a Line2D per stop line, not one collection.
      for segment, colour in zip(view.stop_lines.get_segments(), view.stop_lines.get_colors()):
        ax.plot(segment[:, 0], segment[:, 1], color=colour, lw=2.5)
      view.stop_lines.remove()
      yield figure_to_array(fig)

  ways = (("one view, blitted (FrameGrabber)", blitted), ("one view, the figure redrawn", in_place),
          ("cleared axes, new artists, a line per stop line", rebuilt))
  pixels, rows = {}, []
  for name, frames in ways:
    walls, cpus = [], []
    for _ in range(repeats):
      fig, ax = plt.subplots(figsize=(5.6, 5.6), dpi=70)
      wall, cpu = time.perf_counter(), time.process_time()
      out = list(frames(fig, ax))
      walls.append(time.perf_counter() - wall)
      cpus.append(time.process_time() - cpu)
      plt.close(fig)
    pixels[name] = out
    rows.append((name, 1000 * np.median(walls) / len(out), 1000 * np.median(cpus) / len(out)))
  first = pixels[ways[0][0]]
  route = _route_gif_ms(env, worlds, waypoints, repeats)
  print(f"{len(worlds)} top-down frames of {first[0].shape[1]} x {first[0].shape[0]}, median of {repeats}")
  print("| drawing | ms per frame (wall) | ms per frame (CPU) | pixels differing from the first |")
  print("|---|---|---|---|")
  for name, wall, cpu in rows:
    differ = np.mean([np.mean(np.any(x != y, -1)) for x, y in zip(first, pixels[name])])
    print(f"| {name} | {wall:.1f} | {cpu:.1f} | {100 * differ:.3f} % |")
  print(f"\nthe same drive as a route GIF (write_route_gif, {len(worlds)} frames of 840 x 392), median of {repeats}")
  print("| drawing | ms per frame (wall) | ms per frame (CPU) |")
  print("|---|---|---|")
  for name, (wall, cpu) in route.items():
    print(f"| {name} | {wall:.1f} | {cpu:.1f} |")


def _route_gif_ms(env, worlds, waypoints, repeats: int) -> dict:
  """{drawing: (wall, CPU) median ms per frame} of `write_route_gif` on the drive, blitted and redrawn."""
  import jax

  from mfjax.eval.gifs import write_route_gif

  rng = np.random.default_rng(0)
  steps = len(worlds)
  recordings = {
      "world": jax.tree.map(lambda *x: np.stack(x)[:, None], *worlds),  # [T, 1 slot, ...]
      "outputs": {"image": rng.integers(0, 255, (steps, 1, 160, 704, 3), dtype=np.uint8),
                  "lidar_bev": rng.random((steps, 1, 128, 128, 2), np.float32),
                  "bev": rng.integers(0, 3, (steps, 1, 64, 64)), "semantics": rng.integers(0, 7, (steps, 1, 40, 176)),
                  "depth": rng.random((steps, 1, 40, 176), np.float32), "waypoints": np.asarray(waypoints)[:, None]}}
  out, path = {}, os.path.join(tempfile.mkdtemp(prefix="bench_gif_"), "route.gif")
  for name, blit in (("blitted (FrameGrabber)", True), ("the figure redrawn", False)):
    walls, cpus = [], []
    for _ in range(repeats):
      wall, cpu = time.perf_counter(), time.process_time()
      frames = write_route_gif(path, recordings, 0, env.towns, env.config, title="bench", blit=blit)
      walls.append(time.perf_counter() - wall)
      cpus.append(time.process_time() - cpu)
    out[name] = (1000 * np.median(walls) / frames, 1000 * np.median(cpus) / frames)
  return out


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--frames", type=int, default=76)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--draw", action="store_true", help="also time drawing top-down frames of an expert drive")
  args = parser.parse_args(argv)
  if args.draw:
    draw_frames(args.repeats)
  frames = synthetic_frames(args.frames)
  out = tempfile.mkdtemp(prefix="bench_gif_")
  print(f"{args.frames} frames of {frames[0].shape[1]} x {frames[0].shape[0]}, median of {args.repeats}")
  print("| quantiser | seconds | MB |")
  print("|---|---|---|")
  for name, write in (("median cut + dithering", median_cut_gif), ("fast octree (write_gif)", write_gif)):
    path = os.path.join(out, f"{name.split()[0]}.gif")
    times = []
    for _ in range(args.repeats):
      start = time.perf_counter()
      write(path, frames, 4)
      times.append(time.perf_counter() - start)
    print(f"| {name} | {np.median(times):.2f} | {os.path.getsize(path) / 1e6:.1f} |")


if __name__ == "__main__":
  main()
