"""Running one cell of a study (a row at a seed): train its stages, evaluate, write its result file.

    record = run_cell(study, study.cell("maskfuser-s0"))    # -> results/<study>/maskfuser-s0.json

A cell's work lives in `runs/study/<study>/<cell>/` (out of git): `pretrain/`,
`imitation/` (and `finetune/`) training runs, `closed_loop/agents/<agent>/` (one closed
loop per damage mode) joined into `closed_loop/results.json`,
`open_loop.json`, and `timing.json` (wall seconds per step of the cell,
added to across resumes). Its record, `results/<study>/<cell>.json`, is
written last, once, and is small enough to commit (`CELL_SCHEMA`): the
study's spec of the row, the config of every stage, versions, git commit,
machine, wall times, the training curves, every closed-loop episode and
the open-loop metrics.

Training is shared between cells with the same recipe: before a stage
trains, the records under `results/` (every study's) are searched for one
whose stage had the same config (and the same recipe of the stage it starts
from; `recipe_keys`); when that cell's run directory holds the finished
stage, this cell uses it as it is (read only) and its record names the
source under `trained_in` (the choice is made once, on the cell's first
start, and kept in `trained_in.json`). So the `damage`, `fusion` and `pretrain`
studies' MaskFuser rows evaluate `main`'s trained models instead of
training them again. A stage this cell has started itself is always
finished in its own directory.

Resuming is step by step: a stage whose run holds its final checkpoint is
skipped, a stage with fewer steps continues from its latest checkpoint
(`train_stage(resume=True)`), an evaluation whose file exists is read back
(the closed loop agent by agent).

What a cell has done also goes, as it finishes, to its store beside the
record, `results/<study>/<cell>/` (small enough to commit, so that it
outlives the machine): each stage it trained, as an exported driving model
(`mfjax.train.export`, 2-3 MB at the `cpu` preset, checksummed, its
training curve in meta.json; the pretraining's without the MAE decoder,
which imitation never reads), and each finished closed-loop agent's result
(`closed_loop/<agent>.json`). A cell whose run directory is gone, on
another machine, takes its stages and finished agents from there instead of
training and driving them again, and a stored stage lends itself to other
cells with its recipe like a run does, before its owner's record exists
too (meta.json names the stage's recipe key). The store is written whole or not at all
(a temporary directory renamed into place); a finished cell whose runs are
still here and whose store lacks a stage has it stored when the runner
passes it.

A finished record is never rewritten, and a record that does not parse is
refused, not trusted. `RUN/run.lock` on the cell directory keeps a second
runner off a cell while one works on it.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import platform
import shutil
import subprocess
import time
from collections.abc import Callable
from importlib import metadata
from typing import Optional

from mfjax.configs import upgrade_config_dict
from mfjax.exceptions import CellRecordError
from mfjax.integrity import CHECKSUMS, write_new_json
from mfjax.study.spec import STAGES, Cell, Study

CELL_SCHEMA = 1
RUNS_ROOT = os.path.join("runs", "study")
RESULTS_ROOT = "results"
CURVE_POINTS = 200  # training-curve rows kept per stage in a record
ROUTE_FIELDS = ("suite", "index", "town", "route", "mask_ratio", "repeat", "ds", "rc", "penalty", "status",
                "end_time_s", "length_m", "infractions")


@dataclasses.dataclass(frozen=True)
class Hooks:
  """What a cell calls to train, load and evaluate (None: mfjax's own; tests pass stand-ins).

  train_stage(config, stage, run_dir, resume=, init_from=, progress=) as `mfjax.train.loop.train_stage`;
  load_model(run_dir) -> (config, params, label) as `mfjax.checkpoints.load_model`;
  run_closed_loop(agents, suite, world, mask_ratios, repeats, out_dir, gif_routes, verbose=) as
  `mfjax.eval.report.run_closed_loop` (writes out_dir/results.json);
  open_loop(run_dir, suite, world, frames, mask_ratios, damage, cache_dir) -> {mode: {ratio: metrics}} as
  `open_loop_run`;
  export_model(run_dir, out_dir, extra=) as `mfjax.train.export.export_driving_model`.
  """

  train_stage: Optional[Callable] = None
  load_model: Optional[Callable] = None
  run_closed_loop: Optional[Callable] = None
  open_loop: Optional[Callable] = None
  export_model: Optional[Callable] = None


def cell_dir(study: Study, cell: Cell, runs_root: str = RUNS_ROOT) -> str:
  return os.path.join(runs_root, study.name, cell.name)


def record_path(study: Study, cell: Cell, results_root: str = RESULTS_ROOT) -> str:
  return os.path.join(results_root, study.name, f"{cell.name}.json")


def store_dir(study_name: str, cell_name: str, results_root: str = RESULTS_ROOT) -> str:
  """results/<study>/<cell>/: what of a cell outlives its machine (its stages' driving models, finished agents)."""
  return os.path.join(results_root, study_name, cell_name)


def read_record(path: str) -> dict:
  """A cell record, checked for its schema and keys; CellRecordError names what is wrong."""
  try:
    with open(path) as f:
      record = json.load(f)
  except json.JSONDecodeError as error:
    raise CellRecordError(f"{path} is not valid JSON ({error}); move it away to rerun the cell") from None
  missing = [k for k in ("schema", "study", "cell", "row", "seed", "closed_loop", "provenance") if k not in record]
  if missing:
    raise CellRecordError(f"{path} lacks {missing}; move it away to rerun the cell")
  if record["schema"] != CELL_SCHEMA:
    raise CellRecordError(f"{path} has schema {record['schema']}, this mfjax reads {CELL_SCHEMA}")
  return record


def provenance() -> dict:
  """Versions, git commit, machine and compile options of this process (where a record's numbers came from)."""
  import jax

  from mfjax import compile_options

  versions = {}
  for name in ("mfjax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "brax"):
    try:
      versions[name] = metadata.version(name)
    except metadata.PackageNotFoundError:
      versions[name] = None
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

  def git(*args):
    try:
      return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, timeout=10,
                            check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
      return None

  status = git("status", "--porcelain", "--untracked-files=no")
  cpu = platform.processor()
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
  except OSError:
    pass
  device = jax.devices()[0]
  return {"versions": versions, "git_commit": git("rev-parse", "HEAD"), "git_dirty": bool(status) if status is not None else None,
          "machine": {"host": platform.node(), "cpu": cpu, "cpu_count": os.cpu_count(), "platform": device.platform,
                      "device": device.device_kind, "num_devices": jax.device_count()},
          # What the programs were compiled with (float rounding, not results' meaning, depends on them).
          "compile_options": compile_options.compiler_options(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


class _Timing:
  """CELL/timing.json: wall seconds per step of the cell, summed over the processes that worked on it."""

  def __init__(self, directory: str):
    from mfjax.integrity import write_json_atomic

    self.path, self._write = os.path.join(directory, "timing.json"), write_json_atomic
    self.data = {}
    if os.path.isfile(self.path):
      with open(self.path) as f:
        self.data = json.load(f)

  def add(self, key: str, seconds: float) -> None:
    self.data[key] = self.data.get(key, 0.0) + seconds
    self._write(self.path, self.data)


def _curve(run_dir: str) -> list[dict]:
  """RUN/metrics.jsonl thinned to at most CURVE_POINTS rows (the last one kept); a stored model's is in its meta."""
  from mfjax.checkpoints import is_exported_model
  from mfjax.train.metrics import read_metrics

  if is_exported_model(run_dir):
    return _read_json(os.path.join(run_dir, "meta.json")).get("curve", [])
  rows = read_metrics(os.path.join(run_dir, "metrics.jsonl"))
  if len(rows) > CURVE_POINTS:
    stride = -(-len(rows) // CURVE_POINTS)
    rows = rows[::stride] + ([rows[-1]] if (len(rows) - 1) % stride else [])
  return [{k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()} for row in rows]


def _stage_done(run_dir: str, steps: int) -> bool:
  """Whether run_dir holds a stage trained for `steps`: a run's final checkpoint, or a whole stored model of it."""
  from mfjax.checkpoints import latest_complete_step

  if os.path.isfile(os.path.join(run_dir, "params.msgpack")):
    if not os.path.isfile(os.path.join(run_dir, CHECKSUMS)):  # written last: without it the model is not whole
      return False
    return _read_json(os.path.join(run_dir, "meta.json")).get("step", -1) >= steps
  step, _ = latest_complete_step(os.path.join(run_dir, "checkpoints"))
  return step is not None and step >= steps


def store_stage(run_dir: str, out_dir: str, recipe: str, hooks: Optional[Hooks] = None) -> bool:
  """Exports a finished stage's driving model to out_dir (the cell's store), whole or not at all.

  meta.json gets the stage's training curve and its recipe key (`recipe_keys`), by which other cells find it
  (`find_trained`). The model is written into a sibling temporary directory and renamed into place, so out_dir
  either holds every file with its checksums or does not exist. An existing out_dir is kept as it is (False), even
  one that is not whole, which is then never used (`_stage_done`).
  """
  export = hooks.export_model if hooks is not None and hooks.export_model is not None else None
  if export is None:
    from mfjax.train.export import export_driving_model as export
  if os.path.exists(out_dir):
    return False
  partial = f"{out_dir}.partial-{os.getpid()}"
  if os.path.exists(partial):
    shutil.rmtree(partial)
  os.makedirs(os.path.dirname(out_dir), exist_ok=True)
  export(run_dir, partial, extra={"curve": _curve(run_dir), "recipe": recipe})
  try:
    os.rename(partial, out_dir)
  except OSError:
    if not os.path.isdir(out_dir):
      raise
    shutil.rmtree(partial)  # another process stored the same stage first
    return False
  return True


def stored_progress(study: Study, cell: Cell, results_root: str = RESULTS_ROOT) -> tuple[list[str], list[str]]:
  """(stages, closed-loop agents) the cell's store holds finished: what a new machine need not redo."""
  store = store_dir(study.name, cell.name, results_root)
  stages = [stage for stage, steps in study.stage_steps(cell.row).items()
            if os.path.isdir(os.path.join(store, stage)) and _stage_done(os.path.join(store, stage), steps)]
  agents_dir = os.path.join(store, "closed_loop")
  agents = sorted(f[:-5] for f in os.listdir(agents_dir) if f.endswith(".json")) if os.path.isdir(agents_dir) else []
  return stages, agents


def stage_configs(study: Study, cell: Cell) -> dict[str, dict]:
  """{stage: the stage's full config as a dict (`config_to_dict`)}: what a record stores under "configs"."""
  from mfjax.configs import config_to_dict, get_config

  return {stage: config_to_dict(get_config(study.config, cell.row.variant, study.overrides(cell.row, stage, cell.seed)))
          for stage in study.stage_steps(cell.row)}


def recipe_keys(configs: dict[str, dict]) -> dict[str, str]:
  """{stage: 16 hex digits} naming what a stage's training is: its config and the key of the stage it starts from.

  Two stages with one key train the same network from the same start with the same data stream, so one run
  serves both (`find_trained`). `configs` is `stage_configs`' dict or a record's "configs".
  """
  keys, previous = {}, None
  for stage in STAGES:
    if stage in configs:
      config = upgrade_config_dict(configs[stage])  # a record saved before a config field existed: at its default
      blob = json.dumps({"stage": stage, "config": config, "init": previous}, sort_keys=True)
      keys[stage] = previous = hashlib.sha256(blob.encode()).hexdigest()[:16]
  return keys


def find_trained(study: Study, cell: Cell, steps: dict[str, int], runs_root: str = RUNS_ROOT,
                 results_root: str = RESULTS_ROOT) -> dict[str, tuple[str, str]]:
  """{stage: (run directory, "study/cell")}: finished runs of other cells' records with this cell's recipe per stage.

  Records that do not parse are passed over here (their own cell refuses them); a match counts only for a stage the
  record's cell trained itself, and only when its run directory under `runs_root` still holds the stage's final
  checkpoint or, failing that, the cell's store under `results_root` holds the stage's model (`store_stage`). Then
  the stores of cells without a record are searched by the recipe key each stored stage names in its meta.json.
  """
  keys = recipe_keys(stage_configs(study, cell))
  found: dict[str, tuple[str, str]] = {}
  for path in sorted(glob.glob(os.path.join(results_root, "*", "*.json"))):
    try:
      record = read_record(path)
    except (CellRecordError, OSError, UnicodeDecodeError):
      continue
    if (record["study"], record["cell"]) == (study.name, cell.name) or not isinstance(record.get("configs"), dict):
      continue
    theirs = recipe_keys(record["configs"])
    for stage, key in keys.items():
      if stage in found or theirs.get(stage) != key or stage in (record.get("trained_in") or {}):
        continue
      for run_dir in (os.path.join(runs_root, record["study"], record["cell"], stage),
                      os.path.join(store_dir(record["study"], record["cell"], results_root), stage)):
        if os.path.isdir(run_dir) and _stage_done(run_dir, steps[stage]):
          found[stage] = (run_dir, f"{record['study']}/{record['cell']}")
          break
  # Stages stored by cells that have no record yet (still evaluating, or stopped on another machine).
  for stage, key in keys.items():
    for meta in sorted(glob.glob(os.path.join(results_root, "*", "*", stage, "meta.json"))):
      stored = os.path.dirname(meta)
      owner = os.path.relpath(os.path.dirname(stored), results_root).replace(os.sep, "/")
      try:
        if (stage not in found and owner != f"{study.name}/{cell.name}" and _stage_done(stored, steps[stage])
            and _read_json(meta).get("recipe") == key):
          found[stage] = (stored, owner)
      except CellRecordError:  # a torn meta.json: not lent
        continue
  return found


def lent_runs(study: Study, cell: Cell, runs_root: str = RUNS_ROOT, results_root: str = RESULTS_ROOT,
              keep: bool = False) -> dict[str, tuple[str, str]]:
  """{stage: (run directory, "study/cell")}: the stages this cell takes from other cells.

  Chosen once: the cell's `trained_in.json` when it exists (CellRecordError when a run it names no longer holds
  its finished stage, so a resumed cell evaluates the models it began with or nothing), otherwise `find_trained`
  for the stages the cell has not begun itself, written to `trained_in.json` when `keep` (the runner; `--dry_run`
  only looks).
  """
  directory = cell_dir(study, cell, runs_root)
  steps = study.stage_steps(cell.row)
  path = os.path.join(directory, "trained_in.json")
  if os.path.isfile(path):
    with open(path) as f:
      trained = {stage: (run, source) for stage, (run, source) in json.load(f).items()}
    gone = [run for stage, (run, _) in trained.items() if not (os.path.isdir(run) and _stage_done(run, steps[stage]))]
    if gone:
      raise CellRecordError(f"{directory} takes its training from {gone}, which no longer hold the finished runs; "
                            f"move {directory} away to rerun the cell")
    return trained
  trained = {stage: lent for stage, lent in find_trained(study, cell, steps, runs_root, results_root).items()
             if not os.path.isdir(os.path.join(directory, stage))} if steps else {}
  if trained and keep:
    write_new_json(path, trained)
  return trained


def train_cell(study: Study, cell: Cell, directory: str, timing: _Timing, log: Callable[[str], None],
               hooks: Hooks = Hooks(), progress: bool = False, trained: Optional[dict[str, tuple[str, str]]] = None,
               store: Optional[str] = None) -> dict[str, str]:
  """Trains the cell's stages (skipping finished ones); returns {stage: run directory or stored model}.

  trained: `find_trained`'s runs, used for each stage this cell has not started in its own directory.
  store: the cell's `store_dir`; each stage the cell trains is kept there once finished (`store_stage`), and a
  stage whose run directory is gone (a new machine) is taken from there instead of trained again.
  """
  from mfjax.configs import get_config

  train_stage = hooks.train_stage
  if train_stage is None:
    from mfjax.train.loop import train_stage
  runs, keys = {}, recipe_keys(stage_configs(study, cell))
  for stage, steps in study.stage_steps(cell.row).items():
    run_dir = os.path.join(directory, stage)
    stored = os.path.join(store, stage) if store is not None else None
    if not os.path.isdir(run_dir) and stored is not None and _stage_done(stored, steps):
      runs[stage] = stored
      log(f"{cell.name}: {stage} from its stored model ({stored})")
      continue
    if not os.path.isdir(run_dir) and stage in (trained or {}):
      runs[stage], source = trained[stage]
      log(f"{cell.name}: {stage} from {source} ({runs[stage]})")
      continue
    runs[stage] = run_dir
    if os.path.isdir(run_dir) and _stage_done(run_dir, steps):
      log(f"{cell.name}: {stage} done ({steps} steps)")
    else:
      config = get_config(study.config, cell.row.variant, study.overrides(cell.row, stage, cell.seed))
      resume = os.path.isdir(run_dir)
      log(f"{cell.name}: {stage}, {steps} steps" + (" (resuming)" if resume else ""))
      start = time.perf_counter()
      init_from = {"imitation": runs.get("pretrain"), "finetune": runs.get("imitation")}.get(stage)
      try:
        train_stage(config, "pretrain" if stage == "pretrain" else "imitation", run_dir, resume=resume,
                    init_from=init_from, progress=progress)
      finally:
        timing.add(stage, time.perf_counter() - start)
    if stored is not None and not os.path.exists(stored):
      if store_stage(run_dir, stored, keys[stage], hooks):
        log(f"{cell.name}: {stage} stored ({stored})")
    elif stored is not None and not _stage_done(stored, steps):
      log(f"{cell.name}: {stage} not stored: {stored} exists but is not whole (it is not used either)")
  return runs


def driving_run(runs: dict[str, str]) -> str:
  """The run a trained cell drives with: its last stage's (finetune when it has one, else imitation)."""
  return runs.get("finetune", runs["imitation"])


def _trim_result(result: dict) -> dict:
  routes = [{k: r[k] for k in ROUTE_FIELDS if k in r} for r in result["routes"]]
  return {"suite": result["suite"], "world": result["world"], "agent": result["agent"], "mask_ratios": result["mask_ratios"],
          "repeats": result["repeats"], "summary": result["summary"], "routes": routes, "timing": result["timing"]}


def _agent_name(cell: Cell, damage: str) -> str:
  """The closed-loop agent of a trained cell's row under one damage mode: 'maskfuser', 'maskfuser-token', ..."""
  return cell.row.name + ("" if damage == "patch" else f"-{damage}")


def evaluate_cell(study: Study, cell: Cell, runs: dict[str, str], directory: str, timing: _Timing,
                  log: Callable[[str], None], hooks: Hooks = Hooks(), store: Optional[str] = None) -> dict:
  """The closed loop of the cell (every damage mode of the study; the expert at ratio 0): {mode: result}.

  Each agent (one per damage mode) is evaluated into its own
  `closed_loop/agents/<agent>/results.json`, so a killed evaluation resumes
  at the first agent without results; when all have them, they are joined
  into `closed_loop/results.json`, which is what later runs read. With
  `store`, each finished agent's result (as the record keeps it) is also
  written to `<store>/closed_loop/<agent>.json`, and read from there when
  the run directory lacks it, so an evaluation resumes on another machine.
  """
  out_dir = os.path.join(directory, "closed_loop")
  path = os.path.join(out_dir, "results.json")
  ev = study.evaluation
  if not os.path.isfile(path):
    from mfjax.eval import ExpertAgent, get_suite, model_agent

    run_closed_loop, load_model = hooks.run_closed_loop, hooks.load_model
    if run_closed_loop is None:
      from mfjax.eval.report import run_closed_loop
    if load_model is None:
      from mfjax.checkpoints import load_model
    if cell.row.trained:
      config, params, _ = load_model(driving_run(runs))
      agents = [model_agent(config, params, name=_agent_name(cell, d), damage=d)
                for d in study.damage(cell.row)]
      for agent in agents:
        agent.check_ratios(list(ev.mask_ratios))
    else:
      agents = [ExpertAgent()]
    joined = {}
    for agent in agents:
      agent_dir = os.path.join(out_dir, "agents", agent.name)
      agent_path = os.path.join(agent_dir, "results.json")
      stored = os.path.join(store, "closed_loop", f"{agent.name}.json") if store is not None else None
      if not os.path.isfile(agent_path) and stored is not None and os.path.isfile(stored):
        log(f"{cell.name}: closed loop of {agent.name} from {stored}")
        joined[agent.name] = _read_json(stored)
        continue
      if not os.path.isfile(agent_path):
        log(f"{cell.name}: closed loop of {agent.name}, {ev.suite} x {ev.repeats} repeats at {list(ev.mask_ratios)}")
        start = time.perf_counter()
        run_closed_loop([agent], get_suite(ev.suite), ev.world, list(ev.mask_ratios), ev.repeats, agent_dir, (),
                        verbose=False)
        timing.add("closed_loop", time.perf_counter() - start)
      joined[agent.name] = _read_json(agent_path)[agent.name]
      if stored is not None and not os.path.exists(stored):
        os.makedirs(os.path.dirname(stored), exist_ok=True)
        write_new_json(stored, _trim_result(joined[agent.name]))
    write_new_json(path, joined)
  results = _read_json(path)
  if cell.row.trained:
    names = {d: _agent_name(cell, d) for d in study.damage(cell.row)}
  else:
    names = {"none": next(iter(results))}
  missing = [n for n in names.values() if n not in results]
  if missing:
    raise CellRecordError(f"{path} lacks agents {missing}; move {out_dir} away to rerun its evaluation")
  return {mode: _trim_result(results[name]) for mode, name in names.items()}


def _read_json(path: str) -> dict:
  """A JSON file of a cell's work directory; CellRecordError (not a parse error) when it is not whole."""
  try:
    with open(path) as f:
      return json.load(f)
  except json.JSONDecodeError as error:
    raise CellRecordError(f"{path} is not valid JSON ({error}); move it away to rerun that evaluation") from None


def open_loop_cell(study: Study, cell: Cell, runs: dict[str, str], directory: str, timing: _Timing,
                   log: Callable[[str], None], hooks: Hooks = Hooks()) -> Optional[dict]:
  """The open-loop proxy of a trained cell ({mode: per-ratio metrics}), or None when the study has none."""
  ev = study.evaluation
  if not cell.row.trained or ev.open_loop_frames == 0:
    return None
  evaluate_run = hooks.open_loop or open_loop_run
  path = os.path.join(directory, "open_loop.json")
  if not os.path.isfile(path):
    log(f"{cell.name}: open-loop proxy, {ev.open_loop_frames} frames")
    start = time.perf_counter()
    frames_dir = os.path.join(os.path.dirname(os.path.dirname(directory)), "_frames")  # runs/study/_frames
    result = evaluate_run(driving_run(runs), ev.suite, ev.world, ev.open_loop_frames, list(ev.mask_ratios),
                          list(study.damage(cell.row)), cache_dir=frames_dir)
    write_new_json(path, result)
    timing.add("open_loop", time.perf_counter() - start)
  with open(path) as f:
    return json.load(f)


def open_loop_run(run_dir: str, suite: str, world: str, num_frames: int, mask_ratios: list[float], damage: list[str],
                  cache_dir: str, load_model: Optional[Callable] = None) -> dict:
  """The open-loop proxy of a trained run: {damage mode: {str(ratio): metrics}} (`mfjax.eval.open_loop`).

  The frame set (seed 0) is cached under cache_dir (`runs/study/_frames` for a cell), named by a hash of its spec,
  so every cell of every study whose sensors match renders it once and all are scored on the same frames.
  """
  from mfjax.eval import get_suite
  from mfjax.eval.open_loop import build_frame_set, frame_set_cache, open_loop_metrics

  if load_model is None:
    from mfjax.checkpoints import load_model
  config, params, _ = load_model(run_dir)
  frames = build_frame_set(get_suite(suite), world, config, num_frames,
                           cache=frame_set_cache(cache_dir, get_suite(suite), world, config, num_frames))
  return {mode: open_loop_metrics(config, params, frames, mask_ratios, damage=mode)["ratios"] for mode in damage}


def _store_finished(study: Study, cell: Cell, record: dict, runs_root: str, results_root: str,
                    log: Callable[[str], None], hooks: Hooks) -> None:
  """Stores the models of a finished cell's own stages that its store lacks while their runs are still here."""
  store, keys = store_dir(study.name, cell.name, results_root), recipe_keys(stage_configs(study, cell))
  for stage, steps in study.stage_steps(cell.row).items():
    run_dir, stored = os.path.join(cell_dir(study, cell, runs_root), stage), os.path.join(store, stage)
    if (stage not in (record.get("trained_in") or {}) and not os.path.exists(stored) and os.path.isdir(run_dir)
        and _stage_done(run_dir, steps) and store_stage(run_dir, stored, keys[stage], hooks)):
      log(f"{cell.name}: {stage} stored ({stored})")


def run_cell(study: Study, cell: Cell, runs_root: str = RUNS_ROOT, results_root: str = RESULTS_ROOT,
             log: Callable[[str], None] = print, progress: bool = False, hooks: Hooks = Hooks()) -> dict:
  """Trains and evaluates one cell unless its record exists; returns its record (see the module docstring)."""
  from mfjax.train.run_lock import RunLock

  path = record_path(study, cell, results_root)
  if os.path.exists(path):
    record = read_record(path)
    log(f"{cell.name}: done ({path})")
    _store_finished(study, cell, record, runs_root, results_root, log, hooks)
    return record
  directory = cell_dir(study, cell, runs_root)
  os.makedirs(directory, exist_ok=True)
  origin = provenance()  # the code as this cell starts (a checkout may move on while it runs)
  with RunLock(directory):
    timing = _Timing(directory)
    store = store_dir(study.name, cell.name, results_root)
    trained = lent_runs(study, cell, runs_root, results_root, keep=True)
    runs = train_cell(study, cell, directory, timing, log, hooks, progress, trained, store) if cell.row.trained else {}
    closed = evaluate_cell(study, cell, runs, directory, timing, log, hooks, store)
    open_ = open_loop_cell(study, cell, runs, directory, timing, log, hooks)
    configs = stage_configs(study, cell)
    record = {
        "schema": CELL_SCHEMA, "study": study.name, "cell": cell.name, "row": cell.row.name, "seed": cell.seed,
        "spec": {"row": dataclasses.asdict(cell.row), "config": study.config, "budget": study.stage_steps(cell.row),
                 "set": list(study.set), "evaluation": dataclasses.asdict(study.evaluation)},
        "configs": configs,
        "trained_in": {stage: trained[stage][1] for stage, run in runs.items()
                       if stage in trained and run == trained[stage][0]},
        "training": {stage: _curve(run) for stage, run in runs.items()},
        "closed_loop": closed, "open_loop": open_,
        "wall_s": timing.data, "provenance": dict(origin, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z")),
    }
    write_new_json(path, record)
  log(f"{cell.name}: wrote {path}")
  return record
