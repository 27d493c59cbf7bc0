"""The open-loop proxy: a fixed held-out frame set, and the network's errors on it at each sensor-damage ratio.

    frames = build_frame_set(get_suite("longset6"), "cpu", config, 256, cache="runs/frames_cpu.npz")
    result = open_loop_metrics(config, params, frames, [0.0, 0.25, 0.5, 0.75], damage="patch")
    result["ratios"]["0.5"]["waypoint_l1_m"], result["ratios"]["0.5"]["semantics_miou"]

The frame set (`build_frame_set`). The suite's routes (`Suite.routes(world)`:
the held-out evaluation towns, each route at its suite weather x daylight
preset) are reset with the traffic of closed-loop evaluation repeat `seed`
(`suite.scenario_key(route, seed)`) in the closed loop's env
(`closed_loop.eval_env`, split 'eval') on the route's full length (the
closed loop's counted-length cap is lifted, so no route ends at 100 m). The
privileged expert drives every route (`info['expert_action']` each 20 Hz
frame, as `agents.ExpertAgent`). After `warmup_s` (the car is under way) a
frame is kept every `stride_s` (1 s: about 7 m apart at the expert's
median speed on longset6, not near-duplicates) while its route is still
running, taken time-major (first frame of every route, then the second,
...) until `num_frames`. A route that ends (deviated, blocked, timed out, or
completed at its full length) gives no more frames; if every route ends
first, the build fails naming the count.

A frame is what the closed-loop model agent sees, undamaged
(`sensors.make_sensor_fn` with the route's preset, `model_inputs`), and its
`Labels` from the training labeller (`to_model_batch`, as
`train.driving.DrivingWorld.frame_fn` builds them without augmentation):
waypoints = the expert's `info['expert_waypoints']` (vehicle frame, x
forward, y left, 0.5 s apart), depth / loss.depth_max clipped to [0, 1], the
7 camera semantic classes and the 3-class BEV map. The set depends on the
suite, the world, the sensor-side fields of the config (camera, LiDAR, the
label sizes, loss.depth_max: `frame_set_spec`), `num_frames`, `seed`,
`warmup_s` and `stride_s`, never on the network, so every variant that
shares those sizes is scored on the same frames. With `cache=PATH.npz` it is
written once (atomically, with a sha256 sidecar `PATH.npz.sha256.json`) and
read back afterwards; a file whose bytes differ from its checksum, or that
has none, is an IntegrityError, and one built for another spec is a
`FrameSetMismatch`, never used.

The metrics (`open_loop_metrics`), per mask ratio. Damage is the closed
loop's (`sensing.route_damage`, episode mode, one of `DAMAGE_MODES`; 'token'
only for token models, refused by name as `agents.ModelAgent` refuses it):
frame i's damage key is fold_in(fold_in(PRNGKey(seed), OPEN_LOOP_SALT), i),
the same at every ratio, so a higher ratio blanks a superset of the patches
(or tokens) of a lower one. The ratio is traced: one compile per (model,
damage mode, batch) serves every ratio. The network runs as the agent runs it
(`ModelDriver.predict`, driving mode, `token_keep` for 'token'). Frames go
through in minibatches of `batch`; the last is padded with frame 0 and the
padding is masked out of every sum, so memory is bounded and shapes are
static. Definitions:

  waypoint_l1_m   mean over frames of the mean over the T waypoints and x, y
                  of |predicted - expert| (m), as `losses.waypoint_l1`.
  depth_l1_m      mean over frames and the h x w pixels of
                  |predicted - label| x loss.depth_max (m): the depth loss's
                  L1 unscaled; labels beyond depth_max are clipped to it.
  bev_iou         per BEV class (other, road, lane marking; `Labels.bev`),
                  IoU = TP / (TP + FP + FN) of the argmax over the BEV
                  logits, counted over all pixels of all frames.
  semantics_iou   the same over the 7 camera classes (`scene.SEMANTIC_NAMES`).
  bev_miou, semantics_miou
                  the mean of the per-class IoUs over the classes present
                  in the labels or the predictions of the whole set; a class
                  absent from both (TP + FP + FN = 0) has no IoU (None in the
                  result, NaN in `iou_from_confusion`) and is left out of the mean.

A metric whose head the network lacks (`Predictions` field None) is None.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
from collections.abc import Sequence
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import Config
from mfjax.eval.agents import ModelAgent
from mfjax.eval.closed_loop import as_world, eval_env
from mfjax.eval.sensing import route_damage
from mfjax.eval.suites import Suite
from mfjax.integrity import IntegrityError, sha256_file, write_json_atomic
from mfjax.sensors.observe import LABEL_PREFIX, SensorConfig, make_sensor_fn, to_model_batch
from mfjax.sensors.scene import SEMANTIC_NAMES
from mfjax.configs.world import WorldConfig
from mfjax.types import Labels, Predictions, SensorInput

__all__ = ["BEV_CLASS_NAMES", "FrameSetMismatch", "OpenLoopFrames", "build_frame_set", "confusion_counts",
           "frame_keys", "frame_set_spec", "iou_from_confusion", "load_frame_set", "mean_iou", "metrics_from_sums",
           "open_loop_metrics", "save_frame_set"]

BEV_CLASS_NAMES = ("other", "road", "lane marking")  # Labels.bev, mfjax.sensors.scene.BEV_*
FRAME_SET_FORMAT = 1  # bump when the way frames are chosen or stored changes
OPEN_LOOP_SALT = 0x0B1E  # folded into PRNGKey(seed) for the per-frame damage keys
DEFAULT_BATCH = 16


class FrameSetMismatch(ValueError):
  """A cached frame set was built for another spec (suite, world, sensors, count, seed); the message names the fields."""


# ----------------------------------------------------------------------------- the frame set


@dataclasses.dataclass(frozen=True, eq=False)
class OpenLoopFrames:
  """A fixed held-out frame set (module docstring); numpy leaves with a leading [N]."""

  inputs: SensorInput  # undamaged, as `model_inputs` gives them: image [N, H, W, 3], lidar_bev [N, S, S, 2], ...
  labels: Labels  # the training labeller's: waypoints [N, T, 2] m vehicle frame, depth [N, h, w] in [0, 1], ...
  town: np.ndarray  # [N] int32 index into all towns (an evaluation town)
  route: np.ndarray  # [N] int32 route index within the town
  suite_index: np.ndarray  # [N] int32 the route's place in the suite
  sim_step: np.ndarray  # [N] int32 simulator frames (20 Hz) since the route's reset
  conditions: np.ndarray  # [N] int32 weather * 6 + daylight
  spec: str  # JSON of `frame_set_spec`, what the set was built from

  @property
  def num_frames(self) -> int:
    return int(self.town.shape[0])

  def take(self, rows) -> tuple[SensorInput, Labels]:
    """(inputs, labels) of frames `rows` ([B] int)."""
    rows = np.asarray(rows)
    return jax.tree.map(lambda x: x[rows], self.inputs), jax.tree.map(lambda x: x[rows], self.labels)


def _sensors(sensors: SensorConfig | Config) -> SensorConfig:
  sensors = sensors if isinstance(sensors, SensorConfig) else SensorConfig(sensors)
  if sensors.damage_ratio > 0.0:
    raise ValueError("the open-loop frame set is rendered undamaged (open_loop_metrics applies the damage); "
                     f"SensorConfig.damage_ratio must be 0, got {sensors.damage_ratio}")
  return sensors


def frame_set_spec(suite: Suite, world: WorldConfig | str, sensors: SensorConfig | Config, num_frames: int,
                   seed: int = 0, warmup_s: float = 2.0, stride_s: float = 1.0) -> dict:
  """What a frame set is built from (JSON-ready): two sets with equal specs hold equal frames.

  Of the model config only the sensor side enters (camera, LiDAR, perception
  stride, BEV label size, yaw bins, loss.depth_max), so variants that share
  it share the frame set; `sensors.conditions` does not (each route has its
  suite preset).
  """
  world = as_world(world)
  sensors = _sensors(sensors)
  config = sensors.config
  spec = {
      "format": FRAME_SET_FORMAT, "suite": suite.tag, "suite_seed": suite.seed, "world": dataclasses.asdict(world),
      "camera": dataclasses.asdict(config.camera), "lidar": dataclasses.asdict(config.lidar),
      "perception_stride": config.model.perception_stride, "bev_label_size": config.model.bev_label_size,
      "num_yaw_bins": config.model.num_yaw_bins, "depth_max": config.loss.depth_max,
      "scan": dataclasses.asdict(sensors.lidar_scan), "budget": dataclasses.asdict(sensors.budget),
      "camera_max_hits": sensors.camera_max_hits, "bev_max_samples": sensors.bev_max_samples,
      "num_frames": int(num_frames), "seed": int(seed), "warmup_s": float(warmup_s), "stride_s": float(stride_s),
  }
  return json.loads(json.dumps(spec))  # tuples -> lists, as it reads back from a file


class _Renderer:
  """The jitted pieces of frame-set rendering for one (sensors, world): reset, expert frames, one rendered frame."""

  def __init__(self, sensors: SensorConfig, world: WorldConfig):
    self.config = sensors.config
    self.env = eval_env(world, True)
    self.sensor_fn = make_sensor_fn(sensors, world)
    self.reset = jax.jit(jax.vmap(self.env.reset_to))
    self.advance = jax.jit(self._advance)
    self.render = jax.jit(self._render)

  def _advance(self, state, frames: jax.Array):
    """`frames` ([] int, traced: one compile for the warm-up and the stride) expert-driven frames of every route."""

    def frame(_, s):
      return jax.vmap(self.env.step)(s, s.info["expert_action"])

    return jax.lax.fori_loop(0, frames, frame, state)

  def _render(self, state, conditions: jax.Array):
    """(SensorInput, Labels, running [R] bool, sim step [R]) of every route's current frame."""
    worlds = state.pipeline_state
    obs, labels = jax.vmap(self.sensor_fn, in_axes=(0, None, 0))(worlds, self.env.towns, conditions)
    info = {"expert_waypoints": state.info["expert_waypoints"], **{LABEL_PREFIX + k: v for k, v in labels.items()}}
    inputs, labels = to_model_batch(obs, info, self.config)
    return inputs, labels, state.done == 0, worlds.step


@functools.lru_cache(maxsize=4)
def _renderer(sensors: SensorConfig, world: WorldConfig) -> _Renderer:
  return _Renderer(sensors, world)


def _render_frames(suite: Suite, world: WorldConfig, sensors: SensorConfig, num_frames: int, seed: int,
                   warmup_s: float, stride_s: float, spec: dict, verbose: bool) -> OpenLoopFrames:
  specs = suite.routes(world)
  renderer = _renderer(sensors, world)
  keys = np.stack([np.asarray(suite.scenario_key(s.index, seed)) for s in specs])
  towns = np.asarray([s.town for s in specs], np.int32)
  routes = np.asarray([s.route for s in specs], np.int32)
  conditions = np.asarray([s.conditions for s in specs], np.int32)
  lengths = np.asarray([s.full_length_m for s in specs], np.float32)  # the cap lifted: no route ends at 100 m
  warmup, stride = int(round(warmup_s / world.dt)), int(round(stride_s / world.dt))
  state = renderer.advance(renderer.reset(keys, towns, routes, lengths), warmup)
  kept: list = []  # (inputs, labels, suite index, sim step), time-major
  start = time.perf_counter()
  while len(kept) < num_frames:
    inputs, labels, running, step = jax.tree.map(np.asarray, renderer.render(state, conditions))
    if not running.any():
      raise ValueError(f"open-loop frame set: every route of {suite.tag} on world {world.name!r} ended after "
                       f"{len(kept)} of {num_frames} frames; ask for fewer frames or a shorter stride")
    for r in np.flatnonzero(running)[: num_frames - len(kept)]:
      kept.append((jax.tree.map(lambda x: x[r], inputs), jax.tree.map(lambda x: x[r], labels), r, step[r]))
    if verbose:
      print(f"  frame set: {len(kept)}/{num_frames} frames ({time.perf_counter() - start:.0f} s)", flush=True)
    if len(kept) < num_frames:
      state = renderer.advance(state, stride)
  index = np.asarray([k[2] for k in kept], np.int32)
  return OpenLoopFrames(
      inputs=jax.tree.map(lambda *x: np.stack(x), *[k[0] for k in kept]),
      labels=jax.tree.map(lambda *x: np.stack(x), *[k[1] for k in kept]),
      town=towns[index], route=routes[index], suite_index=np.asarray([specs[i].index for i in index], np.int32),
      sim_step=np.asarray([k[3] for k in kept], np.int32), conditions=conditions[index],
      spec=json.dumps(spec, sort_keys=True))


def frame_set_cache(cache_dir: str, suite: Suite, world: WorldConfig | str, sensors: SensorConfig | Config,
                    num_frames: int) -> str:
  """CACHE_DIR/<suite>_<world>_<N>_<hash of the spec>.npz: where a frame set of seed 0 is kept, so that every
  model whose sensors match (every cell of every study, the attention figure) renders it once."""
  spec = frame_set_spec(suite, world, _sensors(sensors), num_frames)
  digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
  return os.path.join(cache_dir, f"{suite.name}_{as_world(world).name}_{int(num_frames)}_{digest}.npz")


def build_frame_set(suite: Suite, world: WorldConfig | str, sensors: SensorConfig | Config, num_frames: int,
                    seed: int = 0, warmup_s: float = 2.0, stride_s: float = 1.0, cache: Optional[str] = None,
                    verbose: bool = False) -> OpenLoopFrames:
  """The fixed held-out frame set (module docstring), from `cache` when it holds this spec.

  Args:
    suite: the route suite whose routes (held-out towns, presets) are driven.
    world: a WorldConfig or a world preset name (the closed loop's world).
    sensors: the model's Config, or a `SensorConfig` of it (undamaged).
    num_frames: N, frames in the set.
    seed: the closed-loop repeat whose traffic the routes start with (0 = the first).
    warmup_s: s of expert driving before the first kept frame.
    stride_s: s between kept frames of a route.
    cache: optional PATH.npz: read when it exists (checksum and spec
      verified), else written after rendering.
    verbose: print progress.

  Returns:
    `OpenLoopFrames` with N frames.
  """
  if int(num_frames) < 1:
    raise ValueError(f"num_frames must be >= 1, got {num_frames}")
  world = as_world(world)
  if not (warmup_s >= 0.0 and stride_s >= world.dt):
    raise ValueError(f"need warmup_s >= 0 and stride_s >= one frame ({world.dt} s), got {warmup_s}, {stride_s}")
  sensors = _sensors(sensors)
  spec = frame_set_spec(suite, world, sensors, num_frames, seed, warmup_s, stride_s)
  if cache is not None and os.path.exists(cache):
    return load_frame_set(cache, spec)
  frames = _render_frames(suite, world, sensors, int(num_frames), int(seed), warmup_s, stride_s, spec, verbose)
  if cache is not None:
    save_frame_set(frames, cache)
  return frames


def _checksum_path(path: str) -> str:
  return path + ".sha256.json"


def save_frame_set(frames: OpenLoopFrames, path: str) -> None:
  """Writes `frames` to PATH (an .npz, through a temporary name and a rename), then its sha256 sidecar."""
  arrays = {"spec": np.asarray(frames.spec)}
  for group, tree in (("inputs", frames.inputs), ("labels", frames.labels)):
    for field in dataclasses.fields(tree):
      value = getattr(tree, field.name)
      if value is not None:
        arrays[f"{group}/{field.name}"] = np.asarray(value)
  for name in ("town", "route", "suite_index", "sim_step", "conditions"):
    arrays[name] = getattr(frames, name)
  directory = os.path.dirname(path) or "."
  os.makedirs(directory, exist_ok=True)
  tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}.partial")
  with open(tmp, "wb") as f:
    np.savez(f, **arrays)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)
  write_json_atomic(_checksum_path(path), {"sha256": {os.path.basename(path): sha256_file(path)}})


def load_frame_set(path: str, spec: Optional[dict] = None) -> OpenLoopFrames:
  """Reads a frame set written by `save_frame_set`, after its checksum; with `spec`, only if it was built for it.

  Raises IntegrityError when the sidecar is missing or the bytes differ from
  it, and FrameSetMismatch (naming the fields) when `spec` differs.
  """
  sidecar = _checksum_path(path)
  if not os.path.exists(sidecar):
    raise IntegrityError(f"{path} has no checksum ({sidecar} missing): refusing to trust the frame set; delete it to "
                         "re-render")
  try:
    with open(sidecar) as f:
      expected = json.load(f)["sha256"][os.path.basename(path)]
  except (ValueError, KeyError, TypeError) as error:
    raise IntegrityError(f"{sidecar} is not a checksum of {os.path.basename(path)} ({error})") from None
  if sha256_file(path) != expected:
    raise IntegrityError(f"{path} is corrupted: its sha256 differs from {sidecar}; delete both to re-render")
  with np.load(path, allow_pickle=False) as data:
    arrays = {name: data[name] for name in data.files}
  stored = json.loads(str(arrays.pop("spec")))
  if spec is not None and stored != spec:
    fields = sorted(k for k in set(stored) | set(spec) if stored.get(k) != spec.get(k))
    raise FrameSetMismatch(f"{path} holds a frame set built for other {', '.join(fields)} than asked for; "
                           "use another cache path")

  def tree(cls, group):
    return cls(**{f.name: arrays.get(f"{group}/{f.name}") for f in dataclasses.fields(cls)})

  return OpenLoopFrames(inputs=tree(SensorInput, "inputs"), labels=tree(Labels, "labels"),
                        town=arrays["town"], route=arrays["route"], suite_index=arrays["suite_index"],
                        sim_step=arrays["sim_step"], conditions=arrays["conditions"],
                        spec=json.dumps(stored, sort_keys=True))


# ----------------------------------------------------------------------------- metrics


def confusion_counts(labels: jax.Array, predictions: jax.Array, num_classes: int, weights: jax.Array) -> jax.Array:
  """[C, C] int32 counts of (label row, predicted column) over labels, predictions [B, ...] int; weights [B] 0 / 1."""
  index = labels.astype(jnp.int32) * num_classes + predictions.astype(jnp.int32)  # [B, ...]
  w = jnp.broadcast_to(weights.reshape(weights.shape + (1,) * (index.ndim - 1)), index.shape).astype(jnp.int32)
  return jnp.zeros(num_classes * num_classes, jnp.int32).at[index.reshape(-1)].add(w.reshape(-1)).reshape(
      num_classes, num_classes)


def iou_from_confusion(confusion: np.ndarray) -> np.ndarray:
  """[C] IoU = TP / (TP + FP + FN) per class of a [C, C] (label, prediction) count matrix; NaN where the class is
  in neither the labels nor the predictions."""
  confusion = np.asarray(confusion, np.float64)
  tp = np.diag(confusion)
  union = confusion.sum(0) + confusion.sum(1) - tp
  with np.errstate(invalid="ignore", divide="ignore"):
    return np.where(union > 0, tp / union, np.nan)


def mean_iou(confusion: np.ndarray) -> float:
  """The mean IoU over the classes present in the labels or the predictions (NaN when none is)."""
  iou = iou_from_confusion(confusion)
  return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")


def frame_sums(predictions: Predictions, labels: Labels, valid: jax.Array, depth_max: float) -> dict:
  """Per-minibatch sums of one batch ([B] frames, `valid` [B] bool masks the padding); keys of `metrics_from_sums`.

  Returns dict: frames [], waypoint_l1 [B] (m, per frame; 0 where padded),
  and where the head exists depth_l1 [] (sum over frames of the per-frame
  mean in m), bev [3, 3] and semantics [7, 7] int32 confusion counts.
  """
  w = valid.astype(jnp.float32)  # [B]
  error = jnp.abs(predictions.waypoints.astype(jnp.float32) - labels.waypoints.astype(jnp.float32))  # [B, T, 2]
  sums = {"frames": jnp.sum(w), "waypoint_l1": w * jnp.mean(error, axis=(1, 2))}
  if predictions.depth is not None:
    depth = jnp.abs(predictions.depth.astype(jnp.float32) - labels.depth.astype(jnp.float32)) * depth_max  # [B, h, w]
    sums["depth_l1"] = jnp.sum(w * jnp.mean(depth, axis=(1, 2)))
  if predictions.bev is not None:
    sums["bev"] = confusion_counts(labels.bev, jnp.argmax(predictions.bev, -1), len(BEV_CLASS_NAMES), valid)
  if predictions.semantics is not None:
    sums["semantics"] = confusion_counts(labels.semantics, jnp.argmax(predictions.semantics, -1), len(SEMANTIC_NAMES),
                                         valid)
  return sums


def _none_if_nan(x: float) -> Optional[float]:
  return None if not math.isfinite(x) else float(x)


def metrics_from_sums(sums: dict, per_frame_waypoint_l1: np.ndarray) -> dict:
  """The metrics of one ratio (module docstring) from `frame_sums` summed over the batches (host, float64)."""
  frames = float(sums["frames"])
  out: dict[str, Any] = {"frames": int(frames), "waypoint_l1_m": float(np.sum(per_frame_waypoint_l1)) / frames,
                         "depth_l1_m": float(sums["depth_l1"]) / frames if "depth_l1" in sums else None}
  for name, classes in (("bev", BEV_CLASS_NAMES), ("semantics", SEMANTIC_NAMES)):
    if name not in sums:
      out.update({f"{name}_iou": None, f"{name}_miou": None, f"{name}_confusion": None})
      continue
    iou = iou_from_confusion(sums[name])
    out[f"{name}_iou"] = {c: _none_if_nan(v) for c, v in zip(classes, iou)}
    out[f"{name}_miou"] = _none_if_nan(mean_iou(sums[name]))
    out[f"{name}_confusion"] = np.asarray(sums[name]).astype(int).tolist()  # [C, C] (label row, prediction column)
  out["per_frame_waypoint_l1_m"] = [float(x) for x in per_frame_waypoint_l1]
  return out


def frame_keys(seed: int, num_frames: int) -> np.ndarray:
  """[N, 2] uint32 damage keys: frame i's is fold_in(fold_in(PRNGKey(seed), OPEN_LOOP_SALT), i)."""
  base = jax.random.fold_in(jax.random.PRNGKey(seed), OPEN_LOOP_SALT)
  return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_frames)))


@functools.partial(jax.jit, static_argnames="agent")
def _batch(agent: ModelAgent, params, inputs: SensorInput, labels: Labels, keys: jax.Array, ratio: jax.Array,
           valid: jax.Array) -> dict:
  """`frame_sums` of one minibatch at the traced ratio [] under the agent's damage, as the agent calls the network."""
  ratios = jnp.full(valid.shape, ratio, jnp.float32)  # [B]
  damaged, _, _, keep = route_damage(keys, inputs, ratios, agent.damage, agent.config)
  predictions = agent.driver.predict(params, damaged, keep)
  return frame_sums(predictions, labels, valid, agent.config.loss.depth_max)


def _check_frames(config: Config, frames: OpenLoopFrames) -> None:
  image, bev = frames.inputs.image.shape[1:3], frames.inputs.lidar_bev.shape[1]
  want_image, want_bev = (config.camera.height, config.camera.width), config.lidar.bev_size
  steps = frames.labels.waypoints.shape[1]
  if tuple(image) != want_image or bev != want_bev or steps != config.model.num_waypoints:
    raise ValueError(f"the frame set has {image[0]}x{image[1]} images, a {bev}-cell BEV and {steps} waypoints; config "
                     f"{config.name!r} needs {want_image[0]}x{want_image[1]}, {want_bev} and "
                     f"{config.model.num_waypoints}: build the frame set from this config")
  spec = json.loads(frames.spec)
  if spec.get("depth_max") != config.loss.depth_max:
    raise ValueError(f"the frame set's depth labels are scaled by depth_max {spec.get('depth_max')} m, config "
                     f"{config.name!r} uses {config.loss.depth_max} m: build the frame set from this config")


def open_loop_metrics(config: Config, params: Any, frames: OpenLoopFrames, mask_ratios: Sequence[float],
                      damage: str = "patch", seed: int = 0, batch: int = DEFAULT_BATCH) -> dict:
  """The network's open-loop errors on `frames` at each mask ratio (definitions in the module docstring).

  Args:
    config: the network's Config; params: its driving params (`load_model`).
    frames: the frame set (`build_frame_set` from this config's sensor side).
    mask_ratios: ratios in [0, 1) of `damage`.
    damage: a mode of `mfjax.sensors.damage.DAMAGE_MODES` ('token': token models only).
    seed: the per-frame damage keys' seed.
    batch: frames per compiled minibatch (the last is padded and masked).

  Returns:
    dict(damage, seed, frames, batch, bev_classes, semantic_classes,
    ratios {str(ratio): {waypoint_l1_m, depth_l1_m, bev_iou {class: IoU or
    None}, bev_miou, bev_confusion [3][3], semantics_iou, semantics_miou,
    semantics_confusion [7][7], frames, per_frame_waypoint_l1_m [N]}},
    timing {first_call_s: the first minibatch, compile included; eval_s: all of it}).
  """
  agent = ModelAgent(config=config, damage=damage)  # refuses unknown modes, and 'token' for networks without tokens
  ratios = [float(r) for r in mask_ratios]
  if not ratios or any(not 0.0 <= r < 1.0 for r in ratios):
    raise ValueError(f"mask ratios must be in [0, 1) (at least one), got {ratios}")
  agent.check_ratios(ratios)
  if int(batch) < 1:
    raise ValueError(f"batch must be >= 1, got {batch}")
  _check_frames(config, frames)
  num, batch = frames.num_frames, int(batch)
  keys = frame_keys(seed, num)
  starts = range(0, num, batch)
  start = time.perf_counter()
  first_call_s, out = 0.0, {}
  for r_index, ratio in enumerate(ratios):
    totals: dict = {}
    per_frame = np.zeros(num)
    for first in starts:
      rows = np.arange(first, first + batch)
      valid = rows < num
      rows = np.where(valid, rows, 0)  # padding: frame 0, masked out
      inputs, labels = frames.take(rows)
      tick = time.perf_counter()
      sums = jax.tree.map(np.asarray, _batch(agent, params, inputs, labels, keys[rows], np.float32(ratio), valid))
      if r_index == 0 and first == 0:
        first_call_s = time.perf_counter() - tick  # compiles (or reads the cache) and runs one minibatch
      per_frame[rows[valid]] = sums.pop("waypoint_l1")[valid]
      for name, value in sums.items():
        totals[name] = totals.get(name, 0) + value.astype(np.float64 if value.dtype.kind == "f" else np.int64)
    out[str(ratio)] = metrics_from_sums(totals, per_frame)
  eval_s = time.perf_counter() - start
  return {"damage": damage, "seed": int(seed), "frames": num, "batch": batch, "frame_set": json.loads(frames.spec),
          "bev_classes": list(BEV_CLASS_NAMES), "semantic_classes": list(SEMANTIC_NAMES), "ratios": out,
          "timing": {"first_call_s": first_call_s, "eval_s": eval_s}}
