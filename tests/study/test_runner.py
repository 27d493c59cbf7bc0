"""The study runner's bookkeeping, with stand-ins for training and evaluation (no compiles): what runs, what is
skipped or resumed, what is written, and what is refused."""

import copy
import json
import os
import shutil

import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.eval import stats
from mfjax.study import CellRecordError, Hooks, build_report, parse_study, read_record, record_path, run_cell
from mfjax.integrity import write_checksums, write_new_json
from mfjax.study.cell import recipe_keys
from mfjax.exceptions import RunLockedError

ROUTES = 4


def _study(**changes):
  data = {"name": "t", "config": "tiny", "seeds": [0, 1], "pretrain_steps": 4, "imitation_steps": 6,
          "reference": "maskfuser", "evaluation": {"suite": "smoke", "world": "tiny", "repeats": 2,
                                                   "mask_ratios": [0.0, 0.5], "damage": ["patch", "token"],
                                                   "open_loop_frames": 8},
          "rows": [{"name": "expert", "variant": "expert"}, {"name": "maskfuser", "paper_ds": {"0.0": 12.5, "0.5": 12.5}},
                   {"name": "transfuser", "variant": "transfuser", "pretrain": False, "paper_ds": {"0.5": 10.0},
                    "paper_delta_ds": {"0.0": -3.0}}]}
  data.update(changes)
  return parse_study(data)


def _ds(agent: str, ratio: float, index: int, repeat: int) -> float:
  """A made-up score per episode, known to the assertions."""
  base = {"expert": 100.0, "transfuser": 60.0}.get(agent.split("-")[0], 80.0)
  cost = {"transfuser": 60.0}.get(agent.split("-")[0], 40.0) + 5.0 * index  # DS lost per unit of mask ratio
  return base - cost * ratio - 3.0 * index + repeat


class Fakes:
  """Stand-ins that record their calls and write what the real ones write (checkpoints, results.json)."""

  def __init__(self, fail_stage=None, fail_agent=None):
    self.calls, self.fail_stage, self.fail_agent, self.seed_of = [], fail_stage, fail_agent, {}

  def train_stage(self, config, stage, run_dir, resume=False, init_from=None, progress=False):
    self.calls.append(("train", stage, run_dir, resume, init_from, config.train.steps, config.train.seed))
    os.makedirs(run_dir, exist_ok=True)
    steps = [config.train.steps // 2] if self.fail_stage == stage else [config.train.steps // 2, config.train.steps]
    with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
      for step in steps:
        f.write(json.dumps({"step": step, "total": 1.0 / step, "waypoints": 2.0 / step, "samples_per_s": 5.0}) + "\n")
        os.makedirs(os.path.join(run_dir, "checkpoints", str(step), "state"), exist_ok=True)
        open(os.path.join(run_dir, "checkpoints", str(step), "_CHECKPOINT_METADATA"), "w").close()
    if self.fail_stage == stage:
      self.fail_stage = None
      raise KeyboardInterrupt("killed")
    self.seed_of[run_dir] = config.train.seed

  def load_model(self, run_dir):
    self.calls.append(("load", run_dir))
    return get_config("tiny"), None, "x"

  def run_closed_loop(self, agents, suite, world, ratios, repeats, out_dir, gifs, verbose=False):
    self.calls.append(("closed_loop", tuple(a.name for a in agents), tuple(ratios), repeats))
    if self.fail_agent in [a.name for a in agents]:
      self.fail_agent = None
      os.makedirs(out_dir, exist_ok=True)  # killed mid-evaluation: a directory, no results.json
      raise KeyboardInterrupt("killed")
    results = {}
    for agent in agents:
      mine = [0.0] if agent.name == "expert" else ratios
      routes = [{"suite": suite.tag, "index": i, "town": 0, "route": i, "mask_ratio": r, "repeat": k,
                 "ds": _ds(agent.name, r, i, k), "rc": 100.0, "penalty": 1.0, "status": "completed"}
                for r in mine for k in range(repeats) for i in range(ROUTES)]
      summary = {str(float(r)): {k: float(np.mean([x[k] for x in routes if x["mask_ratio"] == r]))
                                 for k in ("ds", "rc", "penalty")} for r in mine}
      results[agent.name] = {"suite": {"tag": suite.tag}, "world": world, "agent": {"name": agent.name},
                             "mask_ratios": mine, "repeats": repeats, "summary": summary, "routes": routes,
                             "timing": {"wall_s": 1.0}}
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "results.json"), "w") as f:
      json.dump(results, f)

  def open_loop(self, run_dir, suite, world, frames, ratios, damage, cache_dir):
    self.calls.append(("open_loop", run_dir, tuple(damage)))
    return {d: {str(float(r)): {"waypoint_l1_m": 1.0 + r} for r in ratios} for d in damage}

  def export_model(self, run_dir, out_dir, extra=None):
    """As export_driving_model: the model files, meta.json with the run's last step, sha256.json last."""
    self.calls.append(("export", run_dir, out_dir))
    step = max(int(s) for s in os.listdir(os.path.join(run_dir, "checkpoints")))
    os.makedirs(out_dir)
    for name, data in (("params.msgpack", run_dir), ("config.json", "{}"),
                       ("meta.json", json.dumps({"source_run": run_dir, "step": step, **(extra or {})}))):
      open(os.path.join(out_dir, name), "w").write(data)
    write_checksums(out_dir, ("config.json", "params.msgpack", "meta.json"))

  def hooks(self):
    return Hooks(self.train_stage, self.load_model, self.run_closed_loop, self.open_loop, self.export_model)


def _run_all(study, tmp_path, fakes):
  return [run_cell(study, c, str(tmp_path / "runs"), str(tmp_path / "results"), log=lambda m: None,
                   hooks=fakes.hooks()) for c in study.cells()]


def test_a_study_runs_every_cell_once_and_a_rerun_skips_them(tmp_path):
  study, fakes = _study(), Fakes()
  records = _run_all(study, tmp_path, fakes)
  assert [r["cell"] for r in records] == ["expert", "maskfuser-s0", "maskfuser-s1", "transfuser-s0", "transfuser-s1"]
  trains = [c for c in fakes.calls if c[0] == "train"]
  runs = str(tmp_path / "runs" / "t")
  assert trains == [
      ("train", "pretrain", f"{runs}/maskfuser-s0/pretrain", False, None, 4, 0),
      ("train", "imitation", f"{runs}/maskfuser-s0/imitation", False, f"{runs}/maskfuser-s0/pretrain", 6, 0),
      ("train", "pretrain", f"{runs}/maskfuser-s1/pretrain", False, None, 4, 1),
      ("train", "imitation", f"{runs}/maskfuser-s1/imitation", False, f"{runs}/maskfuser-s1/pretrain", 6, 1),
      ("train", "imitation", f"{runs}/transfuser-s0/imitation", False, None, 10, 0),
      ("train", "imitation", f"{runs}/transfuser-s1/imitation", False, None, 10, 1),
  ]
  closed = [c for c in fakes.calls if c[0] == "closed_loop"]
  assert closed[0] == ("closed_loop", ("expert",), (0.0, 0.5), 2)
  assert closed[1:3] == [("closed_loop", ("maskfuser",), (0.0, 0.5), 2),  # one agent per damage mode, in turn
                         ("closed_loop", ("maskfuser-token",), (0.0, 0.5), 2)]
  assert closed[5] == ("closed_loop", ("transfuser",), (0.0, 0.5), 2)  # no token damage without joint tokens
  record = read_record(record_path(study, study.cell("maskfuser-s1"), str(tmp_path / "results")))
  assert record["seed"] == 1 and set(record["closed_loop"]) == {"patch", "token"}
  assert record["configs"]["imitation"]["train"]["seed"] == 1 and record["configs"]["pretrain"]["train"]["steps"] == 4
  assert [row["step"] for row in record["training"]["imitation"]] == [3, 6]
  assert record["open_loop"]["token"]["0.5"]["waypoint_l1_m"] == 1.5
  assert set(record["wall_s"]) == {"pretrain", "imitation", "closed_loop", "open_loop"}
  assert record["provenance"]["versions"]["jax"] and record["provenance"]["machine"]["cpu_count"] >= 1
  fakes.calls.clear()
  _run_all(study, tmp_path, fakes)
  assert fakes.calls == []  # every record exists: nothing is trained or evaluated again


def test_a_killed_cell_resumes_its_stage_and_skips_what_finished(tmp_path):
  study = _study(rows=[{"name": "maskfuser"}], seeds=[0])
  cell = study.cell("maskfuser-s0")
  fakes = Fakes(fail_stage="imitation")
  with pytest.raises(KeyboardInterrupt):
    run_cell(study, cell, str(tmp_path / "runs"), str(tmp_path / "results"), log=lambda m: None, hooks=fakes.hooks())
  assert not os.path.exists(record_path(study, cell, str(tmp_path / "results")))
  fakes.calls.clear()
  run_cell(study, cell, str(tmp_path / "runs"), str(tmp_path / "results"), log=lambda m: None, hooks=fakes.hooks())
  trains = [c for c in fakes.calls if c[0] == "train"]
  assert len(trains) == 1 and trains[0][1] == "imitation" and trains[0][3] is True  # pretrain skipped, imitation resumed


def test_a_killed_evaluation_resumes_at_the_first_agent_without_results(tmp_path):
  """The closed loop runs agent by agent: one killed mid-way reruns that agent alone; the record has every mode."""
  study = _study(rows=[{"name": "maskfuser"}], seeds=[0])
  cell = study.cell("maskfuser-s0")
  runs, results = str(tmp_path / "runs"), str(tmp_path / "results")
  fakes = Fakes(fail_agent="maskfuser-token")
  with pytest.raises(KeyboardInterrupt):
    run_cell(study, cell, runs, results, log=lambda m: None, hooks=fakes.hooks())
  closed = f"{runs}/t/maskfuser-s0/closed_loop"
  assert os.path.isfile(f"{closed}/agents/maskfuser/results.json") and not os.path.exists(f"{closed}/results.json")
  fakes.calls.clear()
  record = run_cell(study, cell, runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c for c in fakes.calls if c[0] in ("train", "closed_loop")] == [
      ("closed_loop", ("maskfuser-token",), (0.0, 0.5), 2)]
  assert set(record["closed_loop"]) == {"patch", "token"}
  assert set(json.load(open(f"{closed}/results.json"))) == {"maskfuser", "maskfuser-token"}
  assert record["closed_loop"]["patch"]["routes"][0]["ds"] == _ds("maskfuser", 0.0, 0, 0)

  # A torn per-agent file is refused by name, not trusted.
  other = _study(name="u", rows=[{"name": "maskfuser"}], seeds=[1])  # no twin to lend from
  torn = f"{runs}/u/maskfuser-s1/closed_loop/agents/maskfuser/results.json"
  os.makedirs(os.path.dirname(torn))
  open(torn, "w").write('{"maskfuser": {"su')
  with pytest.raises(CellRecordError, match="agents/maskfuser/results.json is not valid JSON"):
    run_cell(other, other.cell("maskfuser-s1"), runs, results, log=lambda m: None, hooks=fakes.hooks())


def test_a_stage_with_the_same_recipe_is_taken_from_another_studys_finished_cell(tmp_path):
  """Another study's record with this stage's config (and pretraining) lends its run; a new recipe trains."""
  runs, results = str(tmp_path / "runs"), str(tmp_path / "results")
  fakes = Fakes()
  first = _study(name="first", seeds=[0], rows=[{"name": "maskfuser"}], reference="")
  run_cell(first, first.cell("maskfuser-s0"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  second = _study(name="second", seeds=[0, 1], reference="", rows=[
      {"name": "same"}, {"name": "augmented", "imitation_set": ["train.augment_mask_ratio=0.5"]}])
  fakes.calls.clear()
  records = [run_cell(second, c, runs, results, log=lambda m: None, hooks=fakes.hooks()) for c in second.cells()]
  lent = f"{runs}/first/maskfuser-s0"
  trains = [c for c in fakes.calls if c[0] == "train"]
  assert trains == [  # seed 1 has no finished twin; the augmented row's imitation is a new recipe
      ("train", "pretrain", f"{runs}/second/same-s1/pretrain", False, None, 4, 1),
      ("train", "imitation", f"{runs}/second/same-s1/imitation", False, f"{runs}/second/same-s1/pretrain", 6, 1),
      ("train", "imitation", f"{runs}/second/augmented-s0/imitation", False, f"{lent}/pretrain", 6, 0),
      ("train", "imitation", f"{runs}/second/augmented-s1/imitation", False, f"{runs}/second/same-s1/pretrain", 6, 1),
  ]
  by_cell = {r["cell"]: r for r in records}
  assert by_cell["same-s0"]["trained_in"] == {"pretrain": "first/maskfuser-s0", "imitation": "first/maskfuser-s0"}
  assert by_cell["augmented-s0"]["trained_in"] == {"pretrain": "first/maskfuser-s0"}
  assert by_cell["augmented-s1"]["trained_in"] == {"pretrain": "second/same-s1"} and by_cell["same-s1"]["trained_in"] == {}
  assert [row["step"] for row in by_cell["same-s0"]["training"]["imitation"]] == [3, 6]
  assert ("load", f"{lent}/imitation") in fakes.calls  # same-s0 drives the lent model
  assert not os.path.exists(f"{runs}/second/same-s0/pretrain")  # nothing written into or copied from the lender

  assert json.load(open(f"{runs}/second/same-s0/trained_in.json"))["imitation"] == [f"{lent}/imitation",
                                                                                     "first/maskfuser-s0"]

  # A stage the cell began itself is finished where it began; a lender whose run is gone lends its stored model,
  # and one with neither lends nothing.
  third = _study(name="third", seeds=[0], rows=[{"name": "maskfuser"}], reference="")
  os.makedirs(f"{runs}/third/maskfuser-s0/pretrain")
  fakes.calls.clear()
  run_cell(third, third.cell("maskfuser-s0"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c[1:4] for c in fakes.calls if c[0] == "train"] == [
      ("pretrain", f"{runs}/third/maskfuser-s0/pretrain", True)]
  shutil.rmtree(f"{runs}/third/maskfuser-s0/pretrain")
  shutil.rmtree(f"{runs}/second/same-s1")
  fourth = _study(name="fourth", seeds=[1], rows=[{"name": "maskfuser"}], reference="")
  fakes.calls.clear()
  record = run_cell(fourth, fourth.cell("maskfuser-s1"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c for c in fakes.calls if c[0] in ("train", "export")] == []
  assert record["trained_in"] == {"pretrain": "second/same-s1", "imitation": "second/same-s1"}
  assert ("load", f"{results}/second/same-s1/imitation") in fakes.calls
  assert [row["step"] for row in record["training"]["imitation"]] == [3, 6]  # the curve stored with the model
  shutil.rmtree(f"{results}/second/same-s1")
  fifth = _study(name="fifth", seeds=[1], rows=[{"name": "maskfuser"}], reference="")
  fakes.calls.clear()
  record = run_cell(fifth, fifth.cell("maskfuser-s1"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c[1] for c in fakes.calls if c[0] == "train"] == ["pretrain", "imitation"] and record["trained_in"] == {}

  # A killed cell that took its training from a run that is gone since is refused, not retrained under its results.
  sixth = _study(name="sixth", seeds=[0], rows=[{"name": "maskfuser"}], reference="")
  os.makedirs(f"{runs}/sixth/maskfuser-s0")
  write_new_json(f"{runs}/sixth/maskfuser-s0/trained_in.json", {"imitation": [f"{runs}/gone/imitation", "gone/x-s0"]})
  with pytest.raises(CellRecordError, match="no longer hold"):
    run_cell(sixth, sixth.cell("maskfuser-s0"), runs, results, log=lambda m: None, hooks=fakes.hooks())


def test_a_cell_resumes_on_a_new_machine_from_its_store(tmp_path):
  """Each stage and each closed-loop agent the cell finishes is kept under results/ (its store): with runs/ gone,
  the cell trains and drives only what is missing, from the stored models; a store that is not whole is not used."""
  study = _study(rows=[{"name": "maskfuser"}], seeds=[0])
  cell = study.cell("maskfuser-s0")
  runs, results = str(tmp_path / "runs"), str(tmp_path / "results")
  store = f"{results}/t/maskfuser-s0"
  killed = Fakes(fail_stage="imitation")
  with pytest.raises(KeyboardInterrupt):
    run_cell(study, cell, runs, results, log=lambda m: None, hooks=killed.hooks())
  assert os.listdir(store) == ["pretrain"] and os.path.isfile(f"{store}/pretrain/sha256.json")
  shutil.rmtree(runs)  # another machine
  killed = Fakes(fail_agent="maskfuser-token")
  with pytest.raises(KeyboardInterrupt):
    run_cell(study, cell, runs, results, log=lambda m: None, hooks=killed.hooks())
  assert [c for c in killed.calls if c[0] == "train"] == [
      ("train", "imitation", f"{runs}/t/maskfuser-s0/imitation", False, f"{store}/pretrain", 6, 0)]
  assert sorted(os.listdir(f"{store}/closed_loop")) == ["maskfuser.json"]
  shutil.rmtree(runs)
  fakes = Fakes()
  record = run_cell(study, cell, runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c for c in fakes.calls if c[0] in ("train", "export", "closed_loop")] == [
      ("closed_loop", ("maskfuser-token",), (0.0, 0.5), 2)]
  assert ("load", f"{store}/imitation") in fakes.calls and ("open_loop", f"{store}/imitation", ("patch", "token")) in fakes.calls
  assert record["trained_in"] == {}
  assert [row["step"] for row in record["training"]["pretrain"]] == [2, 4]
  assert [row["step"] for row in record["training"]["imitation"]] == [3, 6]
  assert record["closed_loop"]["patch"] == json.load(open(f"{store}/closed_loop/maskfuser.json"))
  assert record["closed_loop"]["patch"]["routes"][0]["ds"] == _ds("maskfuser", 0.0, 0, 0)
  assert sorted(os.listdir(f"{store}/closed_loop")) == ["maskfuser-token.json", "maskfuser.json"]

  # Another study's cell with this recipe takes both stages from the store (here before the owner's record exists),
  # by the recipe key in their meta.json; a stored stage that names no recipe is not lent.
  assert json.load(open(f"{store}/imitation/meta.json"))["recipe"] == recipe_keys(record["configs"])["imitation"]
  os.remove(record_path(study, cell, results))
  twin = _study(name="twin", rows=[{"name": "maskfuser"}], seeds=[0])
  fakes = Fakes()
  record = run_cell(twin, twin.cell("maskfuser-s0"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c for c in fakes.calls if c[0] in ("train", "export")] == []
  assert record["trained_in"] == {"pretrain": "t/maskfuser-s0", "imitation": "t/maskfuser-s0"}
  assert ("load", f"{store}/imitation") in fakes.calls
  meta = json.load(open(f"{store}/imitation/meta.json"))
  del meta["recipe"]
  open(f"{store}/imitation/meta.json", "w").write(json.dumps(meta))
  other_twin = _study(name="twin2", rows=[{"name": "maskfuser"}], seeds=[0])
  fakes = Fakes()
  record = run_cell(other_twin, other_twin.cell("maskfuser-s0"), runs, results, log=lambda m: None,
                    hooks=fakes.hooks())
  assert [c[1:5] for c in fakes.calls if c[0] == "train"] == [
      ("imitation", f"{runs}/twin2/maskfuser-s0/imitation", False, f"{store}/pretrain")]
  assert record["trained_in"] == {"pretrain": "t/maskfuser-s0"}

  # A stage directory in the store without its checksums is neither used nor replaced: the cell trains the stage.
  other = _study(name="u", rows=[{"name": "maskfuser"}], seeds=[1])  # no twin to lend from
  torn = f"{results}/u/maskfuser-s1/pretrain"
  os.makedirs(torn)
  open(f"{torn}/params.msgpack", "w").write("x")
  open(f"{torn}/meta.json", "w").write('{"step": 4}')
  fakes = Fakes()
  run_cell(other, other.cell("maskfuser-s1"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  assert [c[1:5] for c in fakes.calls if c[0] == "train"] == [
      ("pretrain", f"{runs}/u/maskfuser-s1/pretrain", False, None),
      ("imitation", f"{runs}/u/maskfuser-s1/imitation", False, f"{runs}/u/maskfuser-s1/pretrain")]
  assert sorted(os.listdir(torn)) == ["meta.json", "params.msgpack"]


def test_a_finetune_row_fine_tunes_its_imitation_run_and_drives_the_fine_tuned_model(tmp_path):
  """TransFuser* as the paper builds it: a trained TransFuser (here lent by another study) fine-tuned with masked
  augmentation; a killed fine-tuning resumes; the closed loop and the open-loop proxy load the fine-tuned run."""
  runs, results = str(tmp_path / "runs"), str(tmp_path / "results")
  fakes = Fakes()
  plain = {"name": "transfuser", "variant": "transfuser", "pretrain": False}
  first = _study(name="first", seeds=[0], rows=[plain], reference="")
  run_cell(first, first.cell("transfuser-s0"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  second = _study(name="second", seeds=[0], reference="", rows=[
      dict(plain, name="star", finetune_steps=4, finetune_set=["train.augment_mask_ratio=0.5"])])
  killed = Fakes(fail_stage="imitation")  # the first stage this cell trains is the fine-tuning (imitation objective)
  with pytest.raises(KeyboardInterrupt):
    run_cell(second, second.cell("star-s0"), runs, results, log=lambda m: None, hooks=killed.hooks())
  fakes.calls.clear()
  record = run_cell(second, second.cell("star-s0"), runs, results, log=lambda m: None, hooks=fakes.hooks())
  lent, mine = f"{runs}/first/transfuser-s0/imitation", f"{runs}/second/star-s0/finetune"
  assert [c for c in killed.calls if c[0] == "train"] == [("train", "imitation", mine, False, lent, 4, 0)]
  assert [c for c in fakes.calls if c[0] == "train"] == [("train", "imitation", mine, True, lent, 4, 0)]
  assert record["trained_in"] == {"imitation": "first/transfuser-s0"} and record["spec"]["budget"] == {
      "imitation": 10, "finetune": 4}
  assert record["configs"]["imitation"]["train"]["augment_mask_ratio"] == 0.0
  assert record["configs"]["finetune"]["train"]["augment_mask_ratio"] == 0.5
  assert [row["step"] for row in record["training"]["finetune"]] == [2, 4]
  assert ("load", mine) in fakes.calls and ("open_loop", mine, ("patch",)) in fakes.calls
  assert ("load", lent) not in fakes.calls


def test_a_corrupt_record_is_refused_and_kept_and_records_are_never_overwritten(tmp_path):
  study = _study(rows=[{"name": "expert", "variant": "expert"}], reference="")
  cell = study.cell("expert")
  path = record_path(study, cell, str(tmp_path / "results"))
  os.makedirs(os.path.dirname(path))
  with open(path, "w") as f:
    f.write('{"schema": 1, "study": "t"')
  with pytest.raises(CellRecordError, match="not valid JSON"):
    run_cell(study, cell, str(tmp_path / "runs"), str(tmp_path / "results"), log=lambda m: None, hooks=Fakes().hooks())
  assert open(path).read() == '{"schema": 1, "study": "t"'
  with pytest.raises(FileExistsError, match="never overwritten"):
    write_new_json(path, {"a": 1})
  assert open(path).read() == '{"schema": 1, "study": "t"' and os.listdir(os.path.dirname(path)) == ["expert.json"]


def test_a_cell_in_use_is_refused(tmp_path):
  """A live process (here this test's parent) holds the cell's lock: the runner refuses, naming it."""
  import socket

  study = _study(rows=[{"name": "expert", "variant": "expert"}], reference="")
  directory = tmp_path / "runs" / "t" / "expert"
  directory.mkdir(parents=True)
  (directory / "run.lock").write_text(json.dumps({"pid": os.getppid(), "host": socket.gethostname(), "started": "x"}))
  fakes = Fakes()
  with pytest.raises(RunLockedError, match=f"in use by pid {os.getppid()}"):
    run_cell(study, study.cell("expert"), str(tmp_path / "runs"), str(tmp_path / "results"), log=lambda m: None,
             hooks=fakes.hooks())
  assert fakes.calls == []


def test_the_report_tables_agree_with_numpy_on_the_records(tmp_path):
  study, fakes = _study(), Fakes()
  records = _run_all(study, tmp_path, fakes)
  report = build_report(study, records, str(tmp_path / "figures"))
  text = report["markdown"]
  # maskfuser at r = 0.5: every seed's DS is the mean of _ds over routes and repeats (the fakes ignore the seed)
  ds = np.mean([_ds("maskfuser", 0.5, i, k) for i in range(ROUTES) for k in range(2)])
  assert f"| maskfuser |  | 2 | 0.5 | {ds:.1f} | 0.0 | s0 {ds:.1f}, s1 {ds:.1f} |" in text
  # Each seed's DS in its own column, in seed order whichever order the records come in (reversed here).
  changed = copy.deepcopy(records)
  seed1 = next(r for r in changed if r["row"] == "maskfuser" and r["seed"] == 1)
  seed1["closed_loop"]["patch"]["summary"]["0.5"]["ds"] = 12.34
  changed.reverse()
  text_changed = build_report(study, changed, str(tmp_path / "figures_changed"))["markdown"]
  assert f"| maskfuser |  | 2 | 0.5 | {(ds + 12.34) / 2:.1f} | {abs(ds - 12.34) / np.sqrt(2):.1f} | " \
         f"s0 {ds:.1f}, s1 12.3 |" in text_changed
  expert = next(line for line in text.splitlines() if line.startswith("| expert |  | 1 | 0 |"))
  assert " | - | - | [" in expert  # no seed: no std, no per-seed column
  # transfuser minus maskfuser, paired over the 4 routes, 2 seeds each (identical, so the seed level adds nothing)
  per_route_at = lambda a, r: np.array([np.mean([_ds(a, r, i, k) for k in range(2)]) for i in range(ROUTES)])
  ci = stats.paired_difference_ci(per_route_at("maskfuser", 0.0), per_route_at("transfuser", 0.0))
  # ... beside the paper's difference: given at 0 (paper_delta_ds), the two rows' paper_ds apart at 0.5
  assert f"| transfuser | 0 | 2 / 2 | {ci.mean:+.1f} | [{ci.low:+.1f}, {ci.high:+.1f}] | 4 | -3.00 |" in text
  ci0 = ci
  ci_half = stats.paired_difference_ci(per_route_at("maskfuser", 0.5), per_route_at("transfuser", 0.5))
  assert f"| transfuser | 0.5 | 2 / 2 | {ci_half.mean:+.1f} | [{ci_half.low:+.1f}, {ci_half.high:+.1f}] | 4 | -2.50 |" \
      in text
  assert "| expert |  | 1 | 0 |" in text and "## Damage `token`" in text
  assert "| transfuser |" not in text.split("## Damage `token`")[1].split("### Paired")[0]  # no token row for it
  # what damage costs: each seed's per-route DS at 0.5 minus at 0, then transfuser's change minus maskfuser's
  change = lambda a: per_route_at(a, 0.5) - per_route_at(a, 0.0)
  ci = stats.mean_ci(change("maskfuser"))
  kept = 100 * per_route_at("maskfuser", 0.5).mean() / per_route_at("maskfuser", 0.0).mean()
  assert ci.mean == pytest.approx(-0.5 * (40 + 5 * 1.5)) and ci.low < ci.mean < ci.high
  assert f"| maskfuser | 2 | 0.5 | {per_route_at('maskfuser', 0.0).mean():.1f} | {ds:.1f} | {ci.mean:+.1f} | " \
         f"[{ci.low:+.1f}, {ci.high:+.1f}] | {kept:.0f} % |" in text
  kept_ci = ci
  ci = stats.paired_difference_ci(change("maskfuser"), change("transfuser"))
  assert ci.mean == pytest.approx(-10.0)
  assert f"| transfuser | 0.5 | 2 / 2 | {ci.mean:+.1f} | [{ci.low:+.1f}, {ci.high:+.1f}] | 4 |" in text
  # ... and one line per row beside the paper's change (maskfuser's paper_ds: 12.5 at both ratios; transfuser has
  # no paper score at 0, so no paper change)
  interval = lambda c: f"{c.mean:+.1f} [{c.low:+.1f}, {c.high:+.1f}]"  # noqa: E731
  assert f"| maskfuser | 2 | {interval(kept_ci)} (+0.00) | - |" in text
  assert f"| transfuser | 2 | {interval(stats.mean_ci(change('transfuser')))} | {interval(ci)} |" in text
  # the summary beside the paper: the same numbers, one line per row, the paper's in parentheses
  ds0 = lambda a: per_route_at(a, 0.0).mean()
  assert f"| maskfuser |  | 2 | {ds0('maskfuser'):.1f} (12.50) | - | {ds:.1f} (12.50) | - |" in text
  assert (f"| transfuser |  | 2 | {ds0('transfuser'):.1f} | "
          f"{ci0.mean:+.1f} [{ci0.low:+.1f}, {ci0.high:+.1f}] (-3.00) | "
          f"{per_route_at('transfuser', 0.5).mean():.1f} (10.00) | "
          f"{ci_half.mean:+.1f} [{ci_half.low:+.1f}, {ci_half.high:+.1f}] (-2.50) |") in text
  assert f"| expert |  | - | {ds0('expert'):.1f} | {ds0('expert') - ds0('maskfuser'):+.1f} [" in text  # at r = 0 only
  assert next(line for line in text.splitlines() if line.startswith('| expert |  | - |')).endswith('| - | - |')
  assert "waypoint_l1_m" in text
  assert text.count("| 12.50 |") == 4  # the paper's DS beside ours: maskfuser at 2 ratios x 2 damage modes
  # ... and not under a sensor drop, a condition the paper has no score for
  drops = _study(evaluation={"suite": "smoke", "world": "tiny", "repeats": 2, "mask_ratios": [0.0, 0.5],
                             "damage": ["patch", "camera_drop"], "open_loop_frames": 8})
  text = build_report(drops, _run_all(drops, tmp_path / "drops", Fakes()))["markdown"]
  assert "## Damage `camera_drop`" in text and text.count("| 12.50 |") == 2
  drop_differences = text.split("## Damage `camera_drop`")[1].split("### Paired differences")[1].split("###")[0]
  assert "| transfuser | 0 | 2 / 2 |" in drop_differences and " -3.00 |" not in drop_differences
  assert sorted(os.path.basename(p) for p in report["figures"]) == [
      "differences_patch.png", "differences_token.png", "ds_vs_ratio_patch.png", "ds_vs_ratio_token.png",
      "training_imitation.png", "training_pretrain.png"]
  assert all(os.path.getsize(p) > 10_000 for p in report["figures"])


def test_records_made_with_another_recipe_are_refused_by_the_report(tmp_path):
  from mfjax.study import load_records

  study = _study()
  _run_all(study, tmp_path, Fakes())
  assert len(load_records(study, str(tmp_path / "results"))) == 5
  longer = _study(imitation_steps=7)
  with pytest.raises(ValueError, match="budget: .*'imitation': 6.* -> .*'imitation': 7"):
    load_records(longer, str(tmp_path / "results"))
  # a record made before the row had its fine-tuning fields was made with their defaults
  from mfjax.study.report import recipe_differences

  record = read_record(record_path(study, study.cell("maskfuser-s0"), str(tmp_path / "results")))
  for key in ("finetune_steps", "finetune_set"):
    del record["spec"]["row"][key]
  assert recipe_differences(study, record) == []
  finetuned = _study(rows=[{"name": "expert", "variant": "expert"}, {"name": "maskfuser", "finetune_steps": 2},
                           {"name": "transfuser", "variant": "transfuser", "pretrain": False}])
  assert recipe_differences(finetuned, record)[-1:] == ["row.finetune_steps: 0 -> 2"]
  other_eval = _study(evaluation={"suite": "smoke", "world": "tiny", "repeats": 3, "mask_ratios": [0.0, 0.5],
                                  "damage": ["patch", "token"], "open_loop_frames": 8})
  with pytest.raises(ValueError, match="another recipe.*evaluation"):
    load_records(other_eval, str(tmp_path / "results"))


def test_dry_run_names_what_the_store_holds(tmp_path, capsys):
  """`--dry_run` on a new machine: a stored stage and stored closed-loop agents are named, nothing is run."""
  from experiments.study import main

  results = tmp_path / "results"
  store = results / "smoke" / "maskfuser-s0"
  (store / "closed_loop").mkdir(parents=True)
  Fakes().export_model(str(_fake_run(tmp_path / "run", 4)), str(store / "pretrain"))
  write_new_json(str(store / "closed_loop" / "maskfuser.json"), {"summary": {}})
  assert main(["smoke", "--dry_run", "--cells", "maskfuser-s0,maskfuser-s1", "--runs_root", str(tmp_path / "runs"),
               "--results_root", str(results)]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert lines[0] == "maskfuser-s0: to run (closed loop stored for maskfuser)"
  assert lines[1].startswith("  pretrain: ") and lines[1].endswith(" (stored)")
  assert lines[2].startswith("  imitation: ") and not lines[2].endswith(")")
  assert lines[3] == "maskfuser-s1: to run" and not lines[4].endswith(")")
  assert not (tmp_path / "runs").exists()


def _fake_run(run_dir, step):
  os.makedirs(os.path.join(run_dir, "checkpoints", str(step)))
  return run_dir


def _complexity(preset, sizes, batches=(1, 16)):
  """A complexity record of `sizes` {variant: (driving M, GFLOP per frame, ms at the first batch)}."""
  from mfjax.study.complexity import complexity_record

  rows = [dict(variant=v, tables="I", driving_params=int(m * 1e6), total_params=int(m * 2e6), gflop_per_frame=g,
               **{f"ms_b{b}": ms * b for b in batches}) for v, (m, g, ms) in sizes.items()]
  return complexity_record(preset, rows, batches, 3, 250e9, {"machine": {"cpu": "a cpu", "device": "cpu"},
                                                             "git_commit": "0123456789abcdef"})


def test_the_complexity_table_sets_each_rows_network_beside_its_undamaged_score(tmp_path):
  from mfjax.study.complexity import complexity_table
  from mfjax.study.report import undamaged_scores

  study = _study()
  records = _run_all(study, tmp_path, Fakes())
  complexity = {"tiny": _complexity("tiny", {"maskfuser": (0.52, 0.219, 12.1), "transfuser": (0.73, 0.145, 10.6)}),
                "paper": _complexity("paper", {"maskfuser": (58.03, 502.4, 11438.0)}, batches=(1,))}
  report = build_report(study, records, str(tmp_path / "figures"), complexity)
  text = report["markdown"]
  per_route = lambda a: np.array([np.mean([_ds(a, 0.0, i, k) for k in range(2)]) for i in range(ROUTES)])  # noqa: E731
  ci = stats.seeds_routes_mean_ci(np.stack([per_route("maskfuser")] * 2), bounds=(0.0, 100.0))
  assert "## Complexity" in text
  assert (f"| maskfuser | maskfuser | 2 | {per_route('maskfuser').mean():.1f} | [{ci.low:.1f}, {ci.high:.1f}] | "
          "0.52 | 0.219 | 12.1 | 193.6 | 58.03 | 502.4 | 11438 |") in text
  assert "| transfuser | transfuser | 2 |" in text and text.rstrip().count("| expert | expert") == 0
  transfuser = text.split("| transfuser | transfuser | 2 |")[1].split("\n")[0]
  assert transfuser.endswith("| 0.73 | 0.145 | 10.6 | 169.6 | - | - | - |")
  assert "fp32 matmul peak 250.0 GFLOP/s" in text and "commit 0123456789" in text
  assert any(p.endswith("complexity_patch.png") and os.path.getsize(p) > 10_000 for p in report["figures"])
  # without the study's preset's record, or with one network among its rows: no section
  assert "## Complexity" not in build_report(study, records, None, {"paper": complexity["paper"]})["markdown"]
  one_network = _study(rows=[{"name": "expert", "variant": "expert"}, {"name": "maskfuser"},
                             {"name": "ratio90", "pretrain_set": ["train.pretrain_mask_ratio=0.9"]}])
  assert complexity_table(one_network, undamaged_scores(one_network, records, "patch"), complexity) is None
  # a row trained with model.* overrides is not its variant's network: left out, and named
  changed = _study(rows=[{"name": "expert", "variant": "expert"}, {"name": "maskfuser"},
                         {"name": "transfuser", "variant": "transfuser", "pretrain": False, "set": ["model.mbt_dim=32"]}])
  table = complexity_table(changed, undamaged_scores(changed, records, "patch"), complexity)
  assert table is None  # one network left: maskfuser's
  wider = _study(rows=[{"name": "expert", "variant": "expert"}, {"name": "maskfuser"},
                       {"name": "transfuser", "variant": "transfuser", "pretrain": False},
                       {"name": "other", "variant": "transfuser", "pretrain": False, "imitation_set": ["model.mbt_dim=32"]}])
  table = complexity_table(wider, undamaged_scores(wider, records, "patch"), complexity)
  assert "| other |" not in table and "Left out (their networks are not their variants'; `model.*` overrides): other." \
      in table


def test_a_complexity_record_that_cannot_be_used_is_refused_with_its_name(tmp_path):
  from mfjax.exceptions import ComplexityRecordError
  from mfjax.study.complexity import load_complexity, read_complexity

  good = _complexity("tiny", {"maskfuser": (0.52, 0.219, 12.1), "transfuser": (0.73, 0.145, 10.6)})
  (tmp_path / "complexity").mkdir()
  path = tmp_path / "complexity" / "tiny.json"
  path.write_text(json.dumps(good))
  assert load_complexity(str(tmp_path)) == {"tiny": good}

  def refused(data, match, name="tiny.json"):
    bad = tmp_path / "complexity" / name
    bad.write_text(data if isinstance(data, str) else json.dumps(data))
    with pytest.raises(ComplexityRecordError, match=match) as error:
      read_complexity(str(bad))
    assert name in str(error.value)
    bad.unlink()

  refused('{"kind": "complexity", "rows": [', "not valid JSON")
  refused(dict(good, kind="cell"), "not a complexity record")
  refused(dict(good, schema=0), "schema 0")
  refused({k: v for k, v in good.items() if k != "peak_gflops"}, r"lacks \['peak_gflops'\]")
  refused(good, "belongs in tiny.json", name="cpu.json")
  rows = copy.deepcopy(good["rows"])
  del rows[1]["ms_b16"]
  refused(dict(good, rows=rows), r"row 1 \(transfuser\) lacks \['ms_b16'\]")
  rows = copy.deepcopy(good["rows"])
  rows[0]["gflop_per_frame"] = float("nan")
  refused(dict(good, rows=rows), r"\['gflop_per_frame'\] not finite and positive")
  refused(dict(good, rows=good["rows"] + good["rows"][:1]), "variant 'maskfuser' twice")


def test_bench_model_writes_the_complexity_record_a_report_reads(tmp_path, monkeypatch, capsys):
  import sys

  from experiments import bench_model
  from mfjax.study.complexity import read_complexity

  rows = [dict(variant="maskfuser", tables="I", row="MaskFuser", architecture="x", driving_params=520_000,
               total_params=920_000, gflop_per_frame=0.219, ms_b1=12.1, ms_b16=236.3, preset="cpu")]
  path = bench_model.write_complexity(str(tmp_path / "complexity"), "cpu", rows, (1, 16), 5, 97.6e9)
  record = read_complexity(path)
  assert path == str(tmp_path / "complexity" / "cpu.json")
  assert record["rows"] == [{k: rows[0][k] for k in ("variant", "driving_params", "total_params", "gflop_per_frame",
                                                     "tables", "ms_b1", "ms_b16")}]
  assert record["peak_gflops"] == pytest.approx(97.6) and record["provenance"]["machine"]["platform"] == "cpu"
  for argv in (["--json", str(tmp_path)], ["--variants", "--json", str(tmp_path), "--set", "model.dim=8"]):
    monkeypatch.setattr(sys, "argv", ["bench_model", *argv])
    with pytest.raises(SystemExit):
      bench_model.main()
    assert "--json goes with --variants and no --set" in capsys.readouterr().err
