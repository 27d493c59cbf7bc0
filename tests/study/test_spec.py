"""Study files: every committed study loads, gives every row one budget, and a bad file is named."""

import os

import pytest

from mfjax.study import StudyError, load_study, parse_study, study_names
from mfjax.study.spec import STUDIES_DIR


def _minimal(**changes):
  data = {"name": "t", "config": "tiny", "seeds": [0, 1], "pretrain_steps": 4, "imitation_steps": 6,
          "reference": "maskfuser", "evaluation": {"suite": "smoke", "world": "tiny", "repeats": 1,
                                                   "mask_ratios": [0.0, 0.5], "damage": ["patch", "token"]},
          "rows": [{"name": "expert", "variant": "expert"}, {"name": "maskfuser"},
                   {"name": "transfuser", "variant": "transfuser", "pretrain": False, "seeds": [1]}]}
  data.update(changes)
  return data


def test_every_committed_study_loads_and_spends_one_budget_on_every_row():
  names = study_names()
  assert {"main", "damage", "fusion", "pretrain", "smoke"} <= set(names)
  for name in names:
    study = load_study(name)
    totals = {sum(v for k, v in study.stage_steps(r).items() if k != "finetune") for r in study.rows if r.trained}
    assert totals == {study.pretrain_steps + study.imitation_steps}, name  # fine-tuning comes on top
    assert study.reference in [r.name for r in study.rows], name
    assert len({c.name for c in study.cells()}) == len(study.cells()), name


def test_cells_seeds_overrides_and_damage_per_row():
  study = parse_study(_minimal())
  assert [c.name for c in study.cells()] == ["expert", "maskfuser-s0", "maskfuser-s1", "transfuser-s1"]
  assert [c.name for c in study.cells(rows=["maskfuser"], seeds=[1])] == ["maskfuser-s1"]
  maskfuser, transfuser = study.row("maskfuser"), study.row("transfuser")
  assert study.stage_steps(maskfuser) == {"pretrain": 4, "imitation": 6}
  assert study.stage_steps(transfuser) == {"imitation": 10}  # no pretraining: the whole budget on imitation
  assert study.overrides(maskfuser, "imitation", 1)[-2:] == ["train.steps=6", "train.seed=1"]
  assert study.damage(maskfuser) == ("patch", "token")
  assert study.damage(transfuser) == ("patch",)  # TransFuser has no joint tokens to mask
  assert study.damage(study.row("expert")) == ()
  starred = parse_study(_minimal(rows=[{"name": "star", "variant": "transfuser", "pretrain": False, "finetune_steps": 3,
                                        "imitation_set": ["train.log_every=2"],
                                        "finetune_set": ["train.augment_mask_ratio=0.5"]}], reference="")).row("star")
  assert study.stage_steps(starred) == {"imitation": 10, "finetune": 3}  # in training order, on top of the budget
  assert study.overrides(starred, "finetune", 0) == ["train.log_every=2", "train.augment_mask_ratio=0.5",
                                                     "train.steps=3", "train.seed=0"]


@pytest.mark.parametrize("change, message", [
    ({"rows": [{"name": "a", "variant": "nope"}]}, "variant 'nope'"),
    ({"rows": [{"name": "a", "colour": 1}]}, "unknown field.*colour"),
    ({"reference": "nobody"}, "reference 'nobody'"),
    ({"config": "huge"}, "config 'huge'"),
    ({"evaluation": {"suite": "nowhere"}}, "evaluation.suite 'nowhere'"),
    ({"evaluation": {"mask_ratios": [1.0]}}, "mask_ratios"),
    ({"evaluation": {"damage": ["smudge"]}}, "smudge"),
    ({"rows": [{"name": "a", "set": ["model.vit_layers='x'"]}]}, "row 'a' pretrain: override model.vit_layers"),
    ({"rows": [{"name": "a", "seeds": [7]}]}, "seeds \\(7,\\) must be a non-empty subset"),
    ({"rows": [{"name": "a"}, {"name": "a"}]}, "row names repeat"),
    ({"pretrain_steps": 0}, "pretrains but pretrain_steps is 0"),
    ({"rows": [{"name": "a", "finetune_set": ["train.augment_mask_ratio=0.5"]}]}, "finetune_set without finetune_steps"),
    ({"rows": [{"name": "a", "finetune_steps": -1}]}, "finetune_steps must be an int >= 0"),
    ({"rows": [{"name": "a", "finetune_steps": 2, "finetune_set": ["train.nope=1"]}]}, "row 'a' finetune: "),
    ({"rows": [{"name": "e", "variant": "expert", "finetune_steps": 2}]}, "no fine-tuning"),
    ({"rows": [{"name": "a", "paper_delta_ds": {"0.0": -1.0}}]}, "paper_delta_ds .*names no reference"),
    ({"rows": [{"name": "a", "paper_delta_ds": {"0.0": -1.0}}], "reference": "a"}, "and this is that row"),
    ({"rows": [{"name": "a", "paper_ds": {"0.0": 40.0}}, {"name": "b", "paper_ds": {"0.0": 30.0},
                                                           "paper_delta_ds": {"0.0": -5.0}}], "reference": "a"},
     "paper_delta_ds -5.0 at r=0 disagrees with paper_ds \\(30.0 - 40.0\\)"),
    ({"rows": [{"name": "a", "paper_delta_ds": [1.0]}]}, "paper_delta_ds must map mask ratios"),
])
def test_a_bad_study_is_refused_naming_the_field(change, message):
  data = _minimal(**change)
  if "reference" not in change and "rows" in change:
    data["reference"] = ""
  with pytest.raises(StudyError, match=message):
    parse_study(data, "t.toml")


def test_the_papers_difference_is_given_or_derived_from_both_rows_scores():
  study = parse_study(_minimal(rows=[
      {"name": "maskfuser", "paper_ds": {"0.0": 48.0, "0.5": 30.0}},
      {"name": "transfuser", "variant": "transfuser", "pretrain": False, "paper_ds": {"0.5": 20.0},
       "paper_delta_ds": {"0.0": -5.5}},
      {"name": "late", "variant": "late_transfuser", "pretrain": False}]))
  reference, transfuser, late = (study.row(n) for n in ("maskfuser", "transfuser", "late"))
  assert transfuser.paper_difference(reference, 0.0) == -5.5  # given
  assert transfuser.paper_difference(reference, 0.5) == -10.0  # 20.0 - 30.0
  assert late.paper_difference(reference, 0.0) is None and transfuser.paper_difference(reference, 0.25) is None
  fusion = load_study("fusion")  # Table III: MBT + shared ViT 48.07 DS, the other rows as differences from it
  assert fusion.row("none_cnn").paper_difference(fusion.row(fusion.reference), 0.0) == -15.09
  assert all(r.paper_difference(fusion.row(fusion.reference), 0.0) is not None
             for r in fusion.rows if r.name != fusion.reference)


def test_a_study_file_must_parse_and_match_its_name(tmp_path):
  (tmp_path / "broken.toml").write_text("name = [unclosed\n")
  with pytest.raises(StudyError, match="not valid TOML"):
    load_study(str(tmp_path / "broken.toml"))
  (tmp_path / "other.toml").write_text(open(os.path.join(STUDIES_DIR, "smoke.toml")).read())
  with pytest.raises(StudyError, match="must match the file name"):
    load_study(str(tmp_path / "other.toml"))
  with pytest.raises(FileNotFoundError, match="studies: .*main"):
    load_study("no_such_study")
