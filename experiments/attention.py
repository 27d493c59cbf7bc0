"""Attention maps of the shared ViT: a query token's joint-token attention over the range view and the BEV.

    python -m experiments.attention --checkpoint mfjax/assets/cpu_imitation --out docs/attention_cpu_imitation.png
    python -m experiments.attention --checkpoint RUN --query bev:3,2 --query image:1,4 --layer 0
    python -m experiments.attention --checkpoint mfjax/assets/cpu_imitation --situations --out docs/attention_situations_cpu_imitation.png

Renders the camera and LiDAR of a suite route's first frame (the closed
loop's sensors, the route's weather), runs the network once in driving mode
(optionally with --damage token at --ratio) and paints, for each query token,
the head-averaged attention weights that the chosen ViT block used (sown in
`mfjax.layers.attention`, not recomputed) over the patches of the camera and
the BEV. --world picks the world preset of the route (default cpu) and
--set changes its fields (`world.*`). See mfjax/viz/attention.py.

With --situations, the paper's figure instead: from the open-loop frame
set of --suite (default longset6; --frames frames, rendered once and kept
under --frames_cache, where the studies keep theirs), the clearest frame of
each driving situation (`mfjax.eval.situations`: turning right, red light,
following a car, straight, turning left), each painted with the attention
its tokens receive averaged over every query, beside the predicted BEV,
depth and semantics.
"""

from __future__ import annotations

import argparse
import os

from . import config_flags


def main(argv=None) -> str:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_checkpoint(parser)
  parser.add_argument("--suite", default=None, help="route suite (default smoke; longset6 with --situations)")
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
  parser.add_argument("--situations", action="store_true",
                      help="the paper's figure: averaged attention in one frame per driving situation")
  parser.add_argument("--frames", type=int, default=256, help="--situations: frames of the open-loop set searched")
  parser.add_argument("--frames_cache", default="runs/study/_frames", help="--situations: where the frame set is kept")
  args = parser.parse_args(argv)
  if args.situations and (args.query or args.damage != "none"):
    parser.error("--situations averages over every query of undamaged frames: no --query or --damage with it")
  args.suite = args.suite or ("longset6" if args.situations else "smoke")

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
  if args.situations:
    return _situations(args, config, params, label, suite)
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


def _situations(args, config, params, label, suite) -> str:
  import jax
  import numpy as np

  from mfjax.eval.open_loop import build_frame_set, frame_set_cache
  from mfjax.eval.situations import pick_situations, situation_scores
  from mfjax.viz.attention import averaged_attention, camera_share, frame_set_attention, plot_situations

  os.makedirs(args.frames_cache, exist_ok=True)
  frames = build_frame_set(suite, config.world, config, args.frames, verbose=True,
                           cache=frame_set_cache(args.frames_cache, suite, config.world, config, args.frames))
  picks = pick_situations(frames.labels, config)
  if not picks:
    raise SystemExit(f"none of the {args.frames} frames of {suite.tag} shows a situation of mfjax.eval.situations")
  block = args.layer % config.model.vit_layers
  attention, predictions = frame_set_attention(config, params, frames.inputs, block)  # [F, N, N], Predictions [F, ...]
  index = np.asarray([i for _, i in picks])
  pick = lambda tree: jax.tree.map(lambda x: np.asarray(x)[index], tree)  # noqa: E731
  expert = np.asarray(frames.labels.waypoints)[index, -1]  # [K, 2] m, vehicle frame
  names = [f"{name}\nframe {i}, route {frames.suite_index[i]}\nexpert ends at ({x:.1f}, {y:.1f}) m"
           for (name, i), (x, y) in zip(picks, expert)]
  title = (f"{label}: shared-ViT block {block}, attention averaged over every query token, "
           f"{len(picks)} frames of {suite.tag}'s open-loop set")
  path = plot_situations(config, pick(frames.inputs), attention[index], pick(predictions), names, args.out, title)
  print(f"wrote {path}: " + ", ".join(f"{name} = frame {i}" for name, i in picks))
  # A picture is one frame; this is every frame of the set.
  shares = camera_share(config, averaged_attention(attention))  # [F]
  print(f"camera share of the averaged attention, block {block}, over the {len(shares)} frames: "
        f"{100 * shares.mean():.1f} % (std {100 * shares.std(ddof=1):.1f})")
  for name, score in situation_scores(frames.labels, config).items():
    shown = np.isfinite(score)
    if shown.sum() > 1:
      print(f"  {name:16} {shown.sum():4d} frames: {100 * shares[shown].mean():.1f} % (std "
            f"{100 * shares[shown].std(ddof=1):.1f}); the other frames {100 * shares[~shown].mean():.1f} %")
  return path


if __name__ == "__main__":
  main()
