"""Benchmark (not a test): GIF encoding of figure-like frames with Pillow's quantisers.

    python -m experiments.bench_gif                 # 76 frames of 840 x 392, 3 repeats
    python -m experiments.bench_gif --frames 200 --repeats 5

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


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--frames", type=int, default=76)
  parser.add_argument("--repeats", type=int, default=3)
  args = parser.parse_args(argv)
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
