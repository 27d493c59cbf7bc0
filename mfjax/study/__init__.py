"""Studies: the paper's tables as data, run cell by cell, reported from committed results.

    from mfjax.study import load_study, run_cell, write_report

`spec` reads `studies/<name>.toml`; `cell` trains and evaluates one row at
one seed and writes `results/<study>/<cell>.json`; `report` builds the
tables and figures from those files alone. `python -m experiments.study` is
the command line.
"""

from mfjax.study.cell import CellRecordError, Hooks, cell_dir, read_record, record_path, run_cell
from mfjax.study.report import build_report, load_records, write_report
from mfjax.study.spec import Cell, Evaluation, Row, Study, StudyError, load_study, parse_study, study_names

__all__ = ["Cell", "CellRecordError", "Hooks", "Evaluation", "Row", "Study", "StudyError", "build_report", "cell_dir",
           "load_records", "load_study", "parse_study", "read_record", "record_path", "run_cell", "study_names",
           "write_report"]
