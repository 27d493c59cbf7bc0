"""A study: the rows of a paper table, trained and evaluated alike, as data (`studies/<name>.toml`).

    study = load_study("main")                  # studies/main.toml, validated
    for cell in study.cells(): ...              # Cell(row, seed) for every trained row x seed, the expert once

A study file names the preset, the training budget (the same for every
row), the training seeds, the evaluation, and its rows:

    name = "main"
    description = "Table I: ..."
    config = "cpu"                       # mfjax.configs preset of every row
    seeds = [0, 1, 2]
    pretrain_steps = 200                 # the budget of every row
    imitation_steps = 400
    set = ["train.log_every=10"]         # overrides of every row and stage
    reference = "maskfuser"              # paired differences are taken against this row

    [evaluation]
    suite = "longset6"
    world = "cpu"
    repeats = 3
    mask_ratios = [0.0, 0.25, 0.5, 0.75]
    damage = ["patch"]
    open_loop_frames = 256                # 0: no open-loop proxy

    [[rows]]
    name = "maskfuser"
    variant = "maskfuser"                # a key of mfjax.configs.VARIANTS, or "expert"
    paper = "Table I: MaskFuser"
    paper_ds = {"0.0" = 49.05}           # the paper's DS per mask ratio, shown beside ours
    paper_delta_ds = {"0.0" = -2.07}     # or the paper's DS minus its reference row's (Table III's ΔDS)
    pretrain = true                      # stage 1 before imitation
    imitation_set = []                   # overrides of the imitation stage only (also set, pretrain_set)
    seeds = [0]                          # optional: a subset of the study's seeds
    finetune_steps = 0                   # optional: a third stage, imitation again from the imitation run
    finetune_set = []                    # its overrides (after imitation_set), e.g. masked augmentation

**The budget is the same for every row**: `pretrain_steps +
imitation_steps` gradient steps. A row with `pretrain = false` spends all
of them on imitation, so "with pretraining" and "without" compare at one
total number of updates (BUILD_NOTES "Studies"). A row with
`finetune_steps > 0` then fine-tunes its imitation run for that many more
updates (a fresh optimizer, the same seed): the paper's starred baselines,
a trained model fine-tuned with masked augmentation, on top of the budget
as in the paper. The `expert` row trains
nothing and is evaluated once (it is privileged: no sensors, so no damage);
a row without joint tokens skips the `token` damage mode.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from typing import Optional

from mfjax.configs import ConfigError, VARIANTS
from mfjax.exceptions import StudyError

EXPERT = "expert"
STAGES = ("pretrain", "imitation", "finetune")  # in training order; 'finetune' trains with the imitation objective
STUDIES_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "studies")


@dataclasses.dataclass(frozen=True)
class Row:
  """One row of a table: a variant and its recipe."""

  name: str
  variant: str = "maskfuser"  # a key of VARIANTS, or 'expert'
  paper: str = ""  # the paper's table and row it stands for
  pretrain: bool = True
  set: tuple[str, ...] = ()  # overrides of both stages
  pretrain_set: tuple[str, ...] = ()
  imitation_set: tuple[str, ...] = ()
  seeds: Optional[tuple[int, ...]] = None  # None: the study's seeds (a subset of them)
  paper_ds: tuple[tuple[float, float], ...] = ()  # (mask ratio, the paper's DS on CARLA's LongSet6), for the report
  # (mask ratio, the paper's DS minus its reference row's), where the paper gives differences only (Table III)
  paper_delta_ds: tuple[tuple[float, float], ...] = ()
  finetune_steps: int = 0  # > 0: a 'finetune' stage after imitation, initialised from it (beyond the budget)
  finetune_set: tuple[str, ...] = ()  # overrides of the finetune stage (after imitation_set)

  @property
  def trained(self) -> bool:
    return self.variant != EXPERT

  def paper_score(self, ratio: float) -> Optional[float]:
    return dict(self.paper_ds).get(float(ratio))

  def paper_difference(self, reference: "Row", ratio: float) -> Optional[float]:
    """The paper's DS of this row minus `reference`'s at `ratio`: its `paper_delta_ds`, else the difference of
    the two rows' `paper_ds`; None where the paper has neither."""
    delta = dict(self.paper_delta_ds).get(float(ratio))
    if delta is not None:
      return delta
    mine, theirs = self.paper_score(ratio), reference.paper_score(ratio)
    return None if mine is None or theirs is None else mine - theirs


@dataclasses.dataclass(frozen=True)
class Evaluation:
  """How every cell is evaluated: closed loop on `suite` and the open-loop proxy."""

  suite: str = "longset6"
  world: str = "cpu"
  repeats: int = 3
  mask_ratios: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75)
  damage: tuple[str, ...] = ("patch",)  # modes of mfjax.sensors.damage.DAMAGE_MODES
  open_loop_frames: int = 256  # held-out frames of the open-loop proxy (0 = none)


@dataclasses.dataclass(frozen=True)
class Cell:
  """One trained row at one seed (the expert: seed None)."""

  row: Row
  seed: Optional[int]

  @property
  def name(self) -> str:
    return self.row.name if self.seed is None else f"{self.row.name}-s{self.seed}"


@dataclasses.dataclass(frozen=True)
class Study:
  """A study file, parsed (module docstring): the rows, one budget in updates, the seeds and the evaluation."""

  name: str
  rows: tuple[Row, ...]
  pretrain_steps: int
  imitation_steps: int
  description: str = ""
  config: str = "cpu"
  seeds: tuple[int, ...] = (0, 1, 2)
  set: tuple[str, ...] = ()
  reference: str = ""
  evaluation: Evaluation = Evaluation()

  def row(self, name: str) -> Row:
    for row in self.rows:
      if row.name == name:
        return row
    raise StudyError(f"study {self.name!r} has no row {name!r}; its rows are {[r.name for r in self.rows]}")

  def cells(self, rows: Optional[list[str]] = None, seeds: Optional[list[int]] = None) -> list[Cell]:
    """Every (row, seed) to run, in file order; `rows` / `seeds` select (names the unknown ones)."""
    for name in rows or ():
      self.row(name)
    bad = [s for s in seeds or () if s not in self.seeds]
    if bad:
      raise StudyError(f"study {self.name!r} has seeds {list(self.seeds)}, not {bad}")
    out = []
    for row in self.rows:
      if rows and row.name not in rows:
        continue
      if not row.trained:
        out.append(Cell(row, None))
        continue
      out.extend(Cell(row, s) for s in (row.seeds or self.seeds) if not seeds or s in seeds)
    return out

  def cell(self, name: str) -> Cell:
    for cell in self.cells():
      if cell.name == name:
        return cell
    raise StudyError(f"study {self.name!r} has no cell {name!r}; its cells are {[c.name for c in self.cells()]}")

  def damage(self, row: Row) -> tuple[str, ...]:
    """The study's damage modes this row is evaluated under ('token' needs joint tokens; the expert: none)."""
    if not row.trained:
      return ()
    from mfjax.configs import get_config

    model = get_config(self.config, row.variant, [*self.set, *row.set]).model
    tokens = model.architecture == "maskfuser" and model.late_fusion != "cnn"
    return tuple(d for d in self.evaluation.damage if d != "token" or tokens)

  def stage_steps(self, row: Row) -> dict[str, int]:
    """{'pretrain': n, 'imitation': m[, 'finetune': k]} gradient steps of a row, in training order (a row without
    pretraining spends the budget on imitation; fine-tuning comes on top)."""
    if not row.trained:
      return {}
    steps = ({"pretrain": self.pretrain_steps, "imitation": self.imitation_steps} if row.pretrain
             else {"imitation": self.pretrain_steps + self.imitation_steps})
    if row.finetune_steps > 0:
      steps["finetune"] = row.finetune_steps
    return steps

  def overrides(self, row: Row, stage: str, seed: int) -> list[str]:
    """The dotted overrides of one stage of a cell: study, row, stage (finetune: imitation's, then its own), then
    steps and seed."""
    stage_set = {"pretrain": row.pretrain_set, "imitation": row.imitation_set,
                 "finetune": (*row.imitation_set, *row.finetune_set)}[stage]
    return [*self.set, *row.set, *stage_set, f"train.steps={self.stage_steps(row)[stage]}", f"train.seed={seed}"]


def _fields(cls, values: dict, where: str) -> dict:
  names = {f.name: f for f in dataclasses.fields(cls)}
  unknown = sorted(set(values) - set(names))
  if unknown:
    raise StudyError(f"{where}: unknown field(s) {unknown}; fields are {sorted(names)}")
  out = {}
  for key, value in values.items():
    if key in ("paper_ds", "paper_delta_ds"):
      try:
        value = tuple(sorted((float(k), float(v)) for k, v in value.items()))
      except (AttributeError, ValueError):
        raise StudyError(f"{where}: {key} must map mask ratios to scores, e.g. {{\"0.0\" = 49.05}}") from None
    out[key] = tuple(value) if isinstance(value, list) else value
  return out


def parse_study(data: dict, where: str = "study") -> Study:
  """A validated `Study` from a parsed study file (`where` names it in errors)."""
  data = dict(data)
  rows = data.pop("rows", None)
  if not rows:
    raise StudyError(f"{where}: no [[rows]]")
  evaluation = Evaluation(**_fields(Evaluation, data.pop("evaluation", {}), f"{where} [evaluation]"))
  for key in ("name", "pretrain_steps", "imitation_steps"):
    if key not in data:
      raise StudyError(f"{where}: missing {key!r}")
  study = Study(rows=tuple(Row(**_fields(Row, r, f"{where} row {i}")) for i, r in enumerate(rows)),
                evaluation=evaluation, **_fields(Study, data, where))
  validate(study, where)
  return study


def validate(study: Study, where: str) -> None:
  """Raises StudyError naming the first field that cannot run (before anything is trained)."""
  from mfjax.configs import PRESETS, get_config
  from mfjax.eval.suites import SUITES
  from mfjax.sensors.damage import DAMAGE_MODES
  from mfjax.configs import WORLD_PRESETS

  def check(ok, message):
    if not ok:
      raise StudyError(f"{where}: {message}")

  check(study.config in PRESETS, f"config {study.config!r} is not a preset ({sorted(PRESETS)})")
  check(isinstance(study.pretrain_steps, int) and study.pretrain_steps >= 0, "pretrain_steps must be an int >= 0")
  check(isinstance(study.imitation_steps, int) and study.imitation_steps > 0, "imitation_steps must be an int > 0")
  check(len(study.seeds) > 0 and len(set(study.seeds)) == len(study.seeds)
        and all(isinstance(s, int) and s >= 0 for s in study.seeds), f"seeds must be distinct ints >= 0, got {study.seeds}")
  names = [r.name for r in study.rows]
  check(len(set(names)) == len(names), f"row names repeat: {names}")
  check(all(n and n.replace("_", "").replace("-", "").isalnum() for n in names),
        f"row names must be letters, digits, '_' or '-': {names}")
  check(not study.reference or study.reference in names, f"reference {study.reference!r} is not a row ({names})")
  ev = study.evaluation
  check(ev.suite in SUITES, f"evaluation.suite {ev.suite!r} is not a suite ({sorted(SUITES)})")
  check(ev.world in WORLD_PRESETS, f"evaluation.world {ev.world!r} is not a world preset ({sorted(WORLD_PRESETS)})")
  check(isinstance(ev.repeats, int) and ev.repeats >= 1, "evaluation.repeats must be an int >= 1")
  check(len(ev.mask_ratios) > 0 and all(0.0 <= r < 1.0 for r in ev.mask_ratios),
        f"evaluation.mask_ratios must be in [0, 1), got {ev.mask_ratios}")
  bad = [d for d in ev.damage if d not in DAMAGE_MODES]
  check(ev.damage and not bad, f"evaluation.damage {bad or ev.damage} not in {DAMAGE_MODES}")
  check(isinstance(ev.open_loop_frames, int) and ev.open_loop_frames >= 0, "evaluation.open_loop_frames must be an int >= 0")
  for row in study.rows:
    check(isinstance(row.finetune_steps, int) and row.finetune_steps >= 0,
          f"row {row.name!r}: finetune_steps must be an int >= 0, got {row.finetune_steps!r}")
    check(row.finetune_steps > 0 or not row.finetune_set, f"row {row.name!r}: finetune_set without finetune_steps")
    check(not row.paper_delta_ds or (study.reference and row.name != study.reference),
          f"row {row.name!r}: paper_delta_ds is a difference from the study's reference row, "
          + ("and this is that row" if row.name == study.reference else "and the study names no reference"))
    if study.reference and row.name != study.reference:
      reference = study.row(study.reference)
      for ratio, delta in row.paper_delta_ds:
        mine, theirs = row.paper_score(ratio), reference.paper_score(ratio)
        check(mine is None or theirs is None or abs(mine - theirs - delta) < 0.005,
              f"row {row.name!r}: paper_delta_ds {delta} at r={ratio:g} disagrees with paper_ds ({mine} - {theirs})")
    if not row.trained:
      check(not (row.set or row.pretrain_set or row.imitation_set or row.finetune_steps),
            f"row {row.name!r}: the expert takes no overrides and no fine-tuning")
      continue
    check(row.variant in VARIANTS, f"row {row.name!r}: variant {row.variant!r} is not in VARIANTS or 'expert'")
    check(not row.pretrain or study.pretrain_steps > 0, f"row {row.name!r} pretrains but pretrain_steps is 0")
    for stage in study.stage_steps(row):
      try:  # every override and field value, as the run will see it
        get_config(study.config, row.variant, study.overrides(row, stage, study.seeds[0]))
      except ConfigError as error:
        raise StudyError(f"{where}: row {row.name!r} {stage}: {error}") from None
    if row.seeds is not None:
      check(len(row.seeds) > 0 and set(row.seeds) <= set(study.seeds),
            f"row {row.name!r}: seeds {row.seeds} must be a non-empty subset of the study's {study.seeds}")


def load_study(name_or_path: str, studies_dir: str = STUDIES_DIR) -> Study:
  """`studies/<name>.toml` (or a path to a .toml file), parsed and validated."""
  path = name_or_path if name_or_path.endswith(".toml") else os.path.join(studies_dir, f"{name_or_path}.toml")
  if not os.path.isfile(path):
    known = sorted(f[:-5] for f in os.listdir(studies_dir) if f.endswith(".toml")) if os.path.isdir(studies_dir) else []
    raise FileNotFoundError(f"no study file {path}; studies: {known}")
  with open(path, "rb") as f:
    try:
      data = tomllib.load(f)
    except tomllib.TOMLDecodeError as error:
      raise StudyError(f"{path}: not valid TOML: {error}") from None
  study = parse_study(data, path)
  stem = os.path.splitext(os.path.basename(path))[0]
  if study.name != stem:
    raise StudyError(f"{path}: name {study.name!r} must match the file name {stem!r}")
  return study


def study_names(studies_dir: str = STUDIES_DIR) -> list[str]:
  return sorted(f[:-5] for f in os.listdir(studies_dir) if f.endswith(".toml")) if os.path.isdir(studies_dir) else []
