"""The committed results agree with themselves: each study's REPORT.md is what its committed records give, and the
README's tables beside the paper are those reports' (`<!-- STUDY MODE -->` before each, `<!-- STUDY MODE cost -->`
before a table of what damage costs).

So a record committed without rebuilding its report (`python -m experiments.study NAME --report`), or a README
table left behind by a rebuilt one, fails here. Figures are not rebuilt (their lines are left out of the compare).
The intervals come from numpy's seeded `Generator.integers` (`mfjax.eval.stats`): a numpy release that changed that
stream would move them in the last digit, and the reports would be rebuilt then.
"""

import os
import re

import pytest

from mfjax.study import build_report, load_study, study_names
from mfjax.study.report import change_summary_table, load_records, summary_table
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
  built = build_report(study, load_records(study, RESULTS))["markdown"]
  with open(os.path.join(RESULTS, name, "REPORT.md")) as f:
    committed = f.read()
  assert _without_figures(committed) == _without_figures(built), (
      f"results/{name}/REPORT.md is not what results/{name}/*.json give: "
      f"run `python -m experiments.study {name} --report` and commit it")


def test_the_readme_tables_are_the_reports():
  with open(os.path.join(ROOT, "README.md")) as f:
    lines = f.read().splitlines()
  markers = [(i, m.group(1), m.group(2), m.group(3)) for i, line in enumerate(lines)
             if (m := re.fullmatch(r"<!-- (\w+) (\w+)( cost)? -->", line))]
  assert {(name, bool(cost)) for _, name, _, cost in markers} >= {
      ("damage", False), ("fusion", False), ("pretrain", False), ("damage", True)}
  for i, name, mode, cost in markers:
    table = []
    for line in lines[i + 1:]:
      if not line.startswith("|"):
        break
      table.append(line)
    study = load_study(name)
    table_of = change_summary_table if cost else summary_table
    assert "\n".join(table) == table_of(study, load_records(study, RESULTS), mode), (
        f"README.md's table after '{lines[i]}' is not `{name}`'s report: paste its "
        + ("'What damage costs' table" if cost else "'Beside the paper' table") + f" from results/{name}/REPORT.md")
