"""Demo of the MaskFuser network on a synthetic batch: shapes, a short fit, pictures.

    python -m experiments.model_demo                      # cpu preset
    python -m experiments.model_demo --config tiny --steps 10
    python -m experiments.model_demo --set model.early_fusion=plain

`run_model_demo(config)`:
  1. builds the network from the config and reports its parameter count,
     token layout and MBT polar grids;
  2. traces the driving forward pass (mask_ratio 0) and runs a masked
     pretraining forward pass (MAE decoder, 75 % of tokens removed) on a
     synthetic batch;
  3. fits one synthetic batch for `steps` AdamW steps of the pretraining
     objective (reconstruction + every auxiliary loss) inside one jitted
     `lax.scan`, and reports each loss term at the start and the end;
  4. writes pictures: the MBT polar-ray gather geometry and the MAE mask.

The batch is synthetic (`mfjax.synthetic`): noise images with consistent
labels.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np
import optax

from mfjax.configs import VARIANTS, Config, get_config
from mfjax.encodings import num_tokens, token_grids
from mfjax.models import build_model, polar_grids
from mfjax.objective import objective
from mfjax.synthetic import random_batch
from mfjax.train.optimizer import make_optimizer
from mfjax.train.state import config_initialiser, example_inputs
from mfjax.viz import plot_masking, plot_mbt_geometry

from . import config_flags


def run_model_demo(config: Config, steps: int = 30, batch_size: int = 4, mask_ratio: float = 0.75,
                   out_dir: str = "outputs/model_demo", seed: int = 0, log=print) -> dict:
  """Runs the demo and returns a summary dict (also written to out_dir/summary.json)."""
  config.validate()
  reconstruct = config.model.late_fusion != "cnn"  # the CNN late fusion has no tokens to mask
  mask_ratio = mask_ratio if reconstruct else 0.0
  os.makedirs(out_dir, exist_ok=True)
  model = build_model(config)
  k_data, k_init, k_mask = jax.random.split(jax.random.key(seed), 3)
  inputs, labels = random_batch(k_data, config, batch_size)
  start = time.perf_counter()
  _, _, init, _ = config_initialiser(config)  # the initialiser training runs, with the MAE decoder
  params = init(example_inputs(config), k_init).params
  n_params = sum(x.size for x in jax.tree.leaves(params))
  (ih, iw), (bh, bw) = token_grids(config)
  log(f"MaskFuser '{config.name}': {n_params / 1e6:.2f} M parameters (with the MAE decoder); "
      f"early fusion {config.model.early_fusion}, late fusion {config.model.late_fusion}")
  log(f"tokens: camera {ih}x{iw} + BEV {bh}x{bw} = {num_tokens(config)} of width {config.model.token_dim}")
  for stage, grid in enumerate(polar_grids(config)):
    log(f"MBT stage {stage + 1}: polar map {grid.num_bins} depth bins x {grid.num_columns} columns, "
        f"{grid.min_range:.1f}-{grid.max_range:.1f} m")

  predictions, _ = jax.eval_shape(lambda p, x: model.apply(p, x), params, inputs)  # driving mode, shapes only
  log(f"driving mode (mask_ratio 0): waypoints {predictions.waypoints.shape}, depth {predictions.depth.shape}, "
      f"semantics {predictions.semantics.shape}, BEV {predictions.bev.shape}, heatmap {predictions.heatmap.shape}")
  masked, aux = jax.jit(lambda p, x, k: model.apply(p, x, mask_ratio, reconstruct, rngs={"masking": k}))(params, inputs, k_mask)
  if reconstruct:
    lidar = masked.reconstruction_lidar
    log(f"pretraining mode (mask {100 * mask_ratio:.0f} %): {aux['visible'].shape[1]} of {num_tokens(config)} tokens "
        f"encoded, camera reconstruction {masked.reconstruction_image.shape}, "
        f"LiDAR reconstruction {None if lidar is None else lidar.shape}")

  # The paper's AdamW, at a learning rate of at least 1e-3 so that a few steps show the losses move.
  demo_optimizer = dataclasses.replace(config.optimizer, learning_rate=max(config.optimizer.learning_rate, 1e-3))
  optimizer = make_optimizer(demo_optimizer, max(steps, 1))

  def step(carry, rng):
    params, opt_state = carry
    grads, terms = jax.grad(lambda p: objective(p, model, inputs, labels, rng, mask_ratio, reconstruct)[0:2], has_aux=True)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state), terms[0]

  @jax.jit
  def fit(params):
    rngs = jax.random.split(jax.random.key(seed + 1), steps)
    (params, _), terms = jax.lax.scan(step, (params, optimizer.init(params)), rngs)
    return params, terms

  params, terms = fit(params)
  terms = {name: np.asarray(value) for name, value in jax.device_get(terms).items()}
  elapsed = time.perf_counter() - start
  log(f"{steps} {'pretraining' if reconstruct else 'imitation'} steps on one synthetic batch of {batch_size} (mask {100 * mask_ratio:.0f} %):")
  for name, curve in sorted(terms.items()):
    log(f"  {name:22s} {curve[0]:9.4f} -> {curve[-1]:9.4f}")

  pictures = [plot_mbt_geometry(config, os.path.join(out_dir, "mbt_geometry.png"))]
  if reconstruct:
    pictures.append(plot_masking(config, np.asarray(inputs.image[0]), np.asarray(inputs.lidar_bev[0]),
                                 np.asarray(aux["mask"][0]), os.path.join(out_dir, "masking.png")))
  summary = {
      "config": config.name, "parameters": int(n_params), "tokens": num_tokens(config), "steps": steps,
      "loss_first": {k: float(v[0]) for k, v in terms.items()}, "loss_last": {k: float(v[-1]) for k, v in terms.items()},
      "seconds": elapsed, "pictures": pictures,
  }
  with open(os.path.join(out_dir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  log(f"wrote {', '.join(pictures)} and {os.path.join(out_dir, 'summary.json')} ({elapsed:.0f} s in all)")
  return summary


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "cpu")
  parser.add_argument("--variant", default="maskfuser", choices=sorted(VARIANTS), help="ablation variant")
  config_flags.add_set(parser, "model.early_fusion=plain")
  parser.add_argument("--steps", type=int, default=30, help="pretraining steps on one synthetic batch")
  parser.add_argument("--batch_size", type=int, default=4)
  parser.add_argument("--out_dir", default="outputs/model_demo")
  args = parser.parse_args(argv)
  config = get_config(args.config, args.variant, args.set)
  run_model_demo(config, steps=args.steps, batch_size=args.batch_size, out_dir=args.out_dir)


if __name__ == "__main__":
  main()
