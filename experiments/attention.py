"""Attention maps of the shared ViT: a query token's joint-token attention over the range view and the BEV.

    python -m experiments.attention --checkpoint mfjax/assets/cpu_imitation --out docs/attention_cpu_imitation.png
    python -m experiments.attention --checkpoint RUN --query bev:3,2 --query image:1,4 --layer 0

Renders the camera and LiDAR of a suite route's first frame (the closed
loop's sensors, the route's weather), runs the network once in driving mode
(optionally with --damage token at --ratio) and paints, for each query token,
the head-averaged attention weights that the chosen ViT block used (sown in
`mfjax.layers.attention`, not recomputed) over the patches of the camera and
the BEV. --world picks the world preset of the route (default cpu) and
--set changes its fields (`world.*`). See mfjax/viz/attention.py.
"""

from __future__ import annotations

import argparse
import os

from . import config_flags


def main(argv=None) -> str:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_checkpoint(parser)
  parser.add_argument("--suite", default="smoke")
  config_flags.add_world(parser, "cpu", " of the route")
  config_flags.add_set(parser, "world.traffic.num_vehicles=8", "overrides of the world")
  parser.add_argument("--route", type=int, default=0, help="suite route index (its first frame)")
  parser.add_argument("--query", action="append", default=None,
                      help="bev:ROW,COL or image:ROW,COL token (repeatable; default: the BEV token ahead of the ego "
                           "and the centre image token)")
  parser.add_argument("--layer", type=int, default=-1, help="ViT block (default: the last)")
  parser.add_argument("--damage", choices=("none", "token"), default="none", help="token: MAE-mask the tokens at --ratio")
  parser.add_argument("--ratio", type=float, default=0.5)
  parser.add_argument("--out", default="docs/attention.png")
  args = parser.parse_args(argv)

  import jax.numpy as jnp
  import numpy as np

  from mfjax.checkpoints import EMBEDDED_MODEL, load_model
  from mfjax.configs import evaluation_config
  from mfjax.eval import get_suite, model_agent
  from mfjax.eval.closed_loop import episodes, get_loop, initial_carry
  from mfjax.sensors.damage import check_token_ratios
  from mfjax.viz.attention import default_queries, joint_attention, parse_query, plot_attention

  config, params, label = load_model(args.checkpoint or EMBEDDED_MODEL, args.step)
  config = evaluation_config(config, args.world, args.set, sections=("world",))
  try:
    queries = [parse_query(q, config) for q in args.query] if args.query else default_queries(config)
    if args.damage == "token":
      check_token_ratios(config, [args.ratio])
    if not -config.model.vit_layers <= args.layer < config.model.vit_layers:
      raise ValueError(f"--layer {args.layer}: the ViT has {config.model.vit_layers} blocks")
  except ValueError as error:
    parser.error(str(error))
  suite, world = get_suite(args.suite), config.world
  agent = model_agent(config, params, damage="token" if args.damage == "token" else "patch")
  batch = [ep for ep in episodes(suite, world, [0.0], 1) if ep.spec.index == args.route]
  if not batch:
    parser.error(f"--route {args.route}: suite {suite.tag} has routes 0..{len(suite.routes(world)) - 1}")
  loop = get_loop(agent, world, 1)
  carry = initial_carry(loop, suite, batch)
  obs = loop.observe(carry)
  state = carry.agent_state.replace(mask_ratio=jnp.full((1,), args.ratio if args.damage == "token" else 0.0, jnp.float32))
  inputs, _, _, keep = agent.inputs(state, obs)  # token damage leaves the sensors intact
  attention, predictions = joint_attention(config, params, inputs, keep)
  block = args.layer % config.model.vit_layers
  waypoints = np.asarray(predictions.waypoints[0])
  title = (f"{label}, {suite.tag} route {args.route}: shared-ViT block {block}, head-averaged attention"
           + (f", {args.ratio:.0%} of tokens masked" if args.damage == "token" else "")
           + "\nwaypoints (x forward, y left, m): " + ", ".join(f"({x:.1f}, {y:.1f})" for x, y in waypoints))
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  path = plot_attention(config, np.asarray(inputs.image[0]), np.asarray(inputs.lidar_bev[0]),
                        np.asarray(attention[0, block]), queries, args.out, title)
  print(f"wrote {path}")
  return path


if __name__ == "__main__":
  main()
