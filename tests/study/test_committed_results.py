"""The committed results agree with themselves: each study's REPORT.md is what its committed records give, and the
README's tables beside the paper are those reports' (`<!-- STUDY MODE -->` before each, `<!-- STUDY MODE cost -->`
before a table of what damage costs, `<!-- STUDY MODE complexity -->` before one of the rows' sizes and speed, from
the committed `results/complexity/<preset>.json`).

So a record committed without rebuilding its report (`python -m experiments.study NAME --report`), or a README
table left behind by a rebuilt one, fails here. Figures are not rebuilt (their lines are left out of the compare).
The intervals come from numpy's seeded `Generator.integers` (`mfjax.eval.stats`): a numpy release that changed that
stream would move them in the last digit, and the reports would be rebuilt then.
"""

import difflib
import os
import re

import pytest

from mfjax.study import build_report, load_study, study_names
from mfjax.study.complexity import complexity_table, load_complexity
from mfjax.study.report import TABLE_MARKER, load_records, refresh_tables, summary_table, undamaged_scores
from mfjax.study.spec import STUDIES_DIR

ROOT = os.path.dirname(STUDIES_DIR)
RESULTS = os.path.join(ROOT, "results")
STUDIES = [name for name in study_names() if os.path.isfile(os.path.join(RESULTS, name, "REPORT.md"))]


def _without_figures(markdown: str) -> str:
  text = "\n".join(line for line in markdown.splitlines() if not line.startswith("!["))
  return re.sub(r"\n{3,}", "\n\n", text).strip()


def test_the_paper_tables_studies_have_reports():
  assert {"main", "damage", "fusion", "pretrain"} <= set(STUDIES)


@pytest.mark.parametrize("name", STUDIES)
def test_each_committed_report_is_what_its_records_give(name):
  study = load_study(name)
  built = build_report(study, load_records(study, RESULTS), complexity=load_complexity(RESULTS))["markdown"]
  with open(os.path.join(RESULTS, name, "REPORT.md")) as f:
    committed = f.read()
  assert _without_figures(committed) == _without_figures(built), (
      f"results/{name}/REPORT.md is not what results/{name}/*.json give: "
      f"run `python -m experiments.study {name} --report` and commit it")


def test_the_readme_tables_are_the_reports():
  with open(os.path.join(ROOT, "README.md")) as f:
    readme = f.read()
  markers = {(m.group(1), m.group(3)) for m in TABLE_MARKER.finditer(readme)}
  assert markers >= {("damage", None), ("fusion", None), ("pretrain", None), ("damage", " cost"),
                     ("main", " complexity")}
  rebuilt = refresh_tables(readme, RESULTS)
  stale = [line for line in difflib.unified_diff(readme.splitlines(), rebuilt.splitlines(), lineterm="", n=0)
           if line.startswith(("-", "+")) and not line.startswith(("---", "+++"))]
  assert not stale, ("README.md's tables are not the reports': run `python -m experiments.study NAME --report "
                     "--readme README.md`\n" + "\n".join(stale[:6]))


def test_the_committed_complexity_records_cover_every_network_the_studies_train():
  complexity = load_complexity(RESULTS)
  assert {"cpu", "paper"} <= set(complexity)
  variants = {row.variant for name in STUDIES for row in load_study(name).rows if row.trained}
  for preset in ("cpu", "paper"):
    assert variants <= {r["variant"] for r in complexity[preset]["rows"]}, preset


def test_refreshing_replaces_only_the_marked_tables():
  table = summary_table(load_study("pretrain"), load_records(load_study("pretrain"), RESULTS), "patch")
  text = "intro\n\n<!-- pretrain patch -->\n| old | table |\n|---|---|\n\nafter\n| an unmarked | table |\n"
  assert refresh_tables(text, RESULTS) == f"intro\n\n<!-- pretrain patch -->\n{table}\n\nafter\n| an unmarked | table |\n"
  assert refresh_tables(text, RESULTS, only="fusion") == text
  # a complexity table is followed by its line of notes, which is rebuilt with it; what follows is kept
  main = load_study("main")
  table = complexity_table(main, undamaged_scores(main, load_records(main, RESULTS), "patch"), load_complexity(RESULTS))
  assert table.split("\n")[-1].startswith("Measured: ") and table.split("\n")[-2] == ""
  for old in ("| old |\n|---|\n\nMeasured: on another machine.\n", "| old |\n|---|\n"):
    text = f"<!-- main patch complexity -->\n{old}\n- a bullet\n- another\n"
    assert refresh_tables(text, RESULTS) == f"<!-- main patch complexity -->\n{table}\n\n- a bullet\n- another\n"


def test_the_report_cli_rebuilds_that_studys_readme_tables(tmp_path, capsys):
  import shutil

  from experiments.study import main

  results = tmp_path / "results"
  (results / "pretrain").mkdir(parents=True)
  for record in os.listdir(os.path.join(RESULTS, "pretrain")):
    if record.endswith(".json"):
      shutil.copy(os.path.join(RESULTS, "pretrain", record), results / "pretrain")
  readme = tmp_path / "README.md"
  stale = "<!-- pretrain patch -->\n| stale |\n\n<!-- fusion patch -->\n| stale too |\n"
  readme.write_text(stale)
  with pytest.raises(SystemExit):
    main(["pretrain", "--readme", str(readme)])  # --readme without --report
  assert main(["pretrain", "--report", "--readme", str(readme), "--results_root", str(results)]) == 0
  table = summary_table(load_study("pretrain"), load_records(load_study("pretrain"), RESULTS), "patch")
  assert readme.read_text() == f"<!-- pretrain patch -->\n{table}\n\n<!-- fusion patch -->\n| stale too |\n"
  assert (results / "pretrain" / "REPORT.md").read_text() == open(os.path.join(RESULTS, "pretrain", "REPORT.md")).read()
  assert "rebuilt pretrain's tables in" in capsys.readouterr().out
