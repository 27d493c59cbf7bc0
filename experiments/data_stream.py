"""Diagnostic (not a test): the waypoint losses of in-loop runs beside the label scale of the frames they trained on.

    python -m experiments.data_stream --run runs/study/main/maskfuser-s0/imitation \
        --run runs/study/main/transfuser-s0/imitation --out docs/data_stream.png --json data_stream.json

For each run (an in-loop training run directory whose behaviour is the
expert alone, trained on --devices devices) this replays the run's frames without sensors
(`mfjax.train.data_stream`: the same env keys and expert actions, one replay
per distinct world, rollout and seed) and draws, against the update:
  1. the run's logged `waypoints` loss (L1, m) and, dashed, the L1 a zero
     prediction would score on the replay ring the batch came from (the
     mean |label|);
  2. their ratio, the loss relative to the label scale;
  3. the ring's share of frames at rest and its mean ego speed.
`--json` writes the curves (every 10th update) and the runs' losses.
"""

from __future__ import annotations

import argparse
import json
import os


def stream_key(config, stage: str) -> str:
  """What decides a run's frames when the expert drives: the world, the rollout, the seed, the LiDAR rotation."""
  from mfjax.configs import config_to_dict

  tree = config_to_dict(config)
  train = tree["train"]
  rotation = [train["lidar_rotation_deg"], train["lidar_rotation_prob"]] if stage == "imitation" else None
  return json.dumps({"world": tree["world"], "rollout": tree["rollout"], "seed": train["seed"], "rotation": rotation,
                     "lidar": tree["lidar"]["position"]}, sort_keys=True)


def main(argv=None) -> dict:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--run", action="append", required=True, help="training run directory (repeatable)")
  parser.add_argument("--out", default="docs/data_stream.png", help="the figure (PNG)")
  parser.add_argument("--json", default=None, help="also write the curves here")
  parser.add_argument("--devices", type=int, default=1, help="the devices the runs trained on (their envs' keys)")
  args = parser.parse_args(argv)

  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  from mfjax.checkpoints import run_info
  from mfjax.train.data_stream import check_expert_behaviour, replay_label_stream, ring_means
  from mfjax.train.metrics import read_metrics

  runs = []
  for run in args.run:
    metrics = os.path.join(run, "metrics.jsonl")
    if not os.path.isfile(metrics):
      parser.error(f"--run {run}: no metrics.jsonl (expected a training run directory)")
    config, stage, _ = run_info(run)
    try:
      check_expert_behaviour(config, stage)
    except ValueError as error:
      parser.error(f"--run {run}: {error}")
    rows = [r for r in read_metrics(metrics) if "waypoints" in r]
    if not rows:
      parser.error(f"--run {run}: its metrics have no waypoints loss (a {stage} run without that term)")
    runs.append({"run": run, "stage": stage, "config": config, "key": stream_key(config, stage), "rows": rows})

  streams = {}
  for key in dict.fromkeys(r["key"] for r in runs):
    mine = [r for r in runs if r["key"] == key]
    updates = max(r["rows"][-1]["step"] for r in mine)
    config = mine[0]["config"]
    print(f"replaying seed {config.train.seed}: {updates} updates of {config.rollout.num_envs} envs "
          f"({', '.join(r['run'] for r in mine)})", flush=True)
    stream = replay_label_stream(config, mine[0]["stage"], updates, args.devices)
    streams[key] = ring_means(stream, config.rollout, updates)

  keys = list(streams)
  fig, axes = plt.subplots(3, len(keys), figsize=(7.5 * len(keys), 9), sharex="col", squeeze=False)
  for col, key in enumerate(keys):
    ring = streams[key]
    seed = json.loads(key)["seed"]
    top, mid, low = axes[:, col]
    for r in (r for r in runs if r["key"] == key):
      steps = np.array([row["step"] for row in r["rows"]])
      loss = np.array([row["waypoints"] for row in r["rows"]])
      label = os.path.basename(os.path.dirname(os.path.abspath(r["run"]))) or r["run"]
      top.plot(steps, loss, label=label)
      mid.plot(steps, loss / ring["zero_l1_m"][steps - 1], label=label)
    top.plot(ring["update"], ring["zero_l1_m"], "k--", label="ring: zero prediction")
    top.set_title(f"seed {seed}")
    top.set_ylabel("waypoint L1 (m)")
    mid.set_ylabel("loss / ring's zero-prediction L1")
    low.plot(ring["update"], ring["at_rest"], "k", label="ring: share at rest")
    low.set_ylabel("share of ring frames at rest")
    low.set_xlabel("update")
    speed = low.twinx()
    speed.plot(ring["update"], ring["speed_mps"], color="tab:red", label="ring: mean speed")
    speed.set_ylabel("mean ego speed (m/s)", color="tab:red")
    top.legend(fontsize=8)
    low.legend(fontsize=8, loc="upper left")
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  fig.savefig(args.out, dpi=90)
  plt.close(fig)
  print(f"wrote {args.out}")

  out = {"streams": [{"seed": json.loads(k)["seed"], "runs": [r["run"] for r in runs if r["key"] == k],
                      **{name: np.asarray(v)[9::10].tolist() for name, v in streams[k].items()}} for k in keys],
         "runs": [{"run": r["run"], "stage": r["stage"], "steps": [row["step"] for row in r["rows"]],
                   "waypoints": [row["waypoints"] for row in r["rows"]]} for r in runs]}
  if args.json:
    with open(args.json, "w") as f:
      json.dump(out, f, indent=1)
    print(f"wrote {args.json}")
  return out


if __name__ == "__main__":
  main()
