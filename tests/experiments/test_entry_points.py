"""Entry points run end to end with the tiny preset and fail clearly on bad arguments."""

import json
import os
import subprocess
import sys

import pytest

from experiments import model_demo


@pytest.mark.slow(seconds=130)
def test_model_demo_runs_and_writes_its_pictures(tmp_path):
  model_demo.main(["--config", "tiny", "--steps", "3", "--batch_size", "2", "--out_dir", str(tmp_path)])
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["tokens"] == 8 and summary["steps"] == 3
  assert summary["loss_last"]["total"] < summary["loss_first"]["total"]
  for picture in ("mbt_geometry.png", "masking.png"):
    assert (tmp_path / picture).stat().st_size > 10_000


def test_model_demo_rejects_a_bad_override(tmp_path, capsys):
  from mfjax.configs import ConfigError

  with pytest.raises(ConfigError, match="no field 'vit_layer'"):
    model_demo.main(["--config", "tiny", "--set", "model.vit_layer=2", "--out_dir", str(tmp_path)])
  assert not os.listdir(tmp_path)  # nothing written before the config is known to be good


HELP_MODULES = [
    "experiments.model_demo",
    "experiments.bench_model",
    "experiments.bench_env",
    "experiments.bench_sensors",
    "experiments.render_sensors",
    "experiments.render_rollout",
    "experiments.pretrain",
    "experiments.train",
    "experiments.record_dataset",
    "experiments.bench_train",
    "experiments.hlo_ops",
    "experiments.attention",
    "experiments.data_stream",
    "experiments.profile_train",
    "experiments.bench_compile_flags",
    "experiments.suite_report",
    "experiments.results_ci",
    "experiments.bench_gif",
    "experiments.bench_towns",
    "experiments.flop_estimate",
    "experiments.evaluate_expert",
    "experiments.closed_loop",
    "experiments.open_loop",
    "experiments.bench_closed_loop",
    "experiments.variants",
    "experiments.study",
]

# `python -m NAME --help` for every NAME in one interpreter: runpy runs each module as __main__.
_HELP_SCRIPT = """
import contextlib, io, json, runpy, sys
out = {}
for name in sys.argv[1:]:
  buffer, code = io.StringIO(), None
  sys.argv = [name, "--help"]
  with contextlib.redirect_stdout(buffer):
    try:
      runpy.run_module(name, run_name="__main__", alter_sys=True)
    except SystemExit as exit:
      code = exit.code
  out[name] = {"code": code, "stdout": buffer.getvalue()}
print(json.dumps(out))
"""


def test_the_attention_figure_by_situation_refuses_a_query_or_damage(capsys):
  from experiments import attention

  for extra in (["--query", "bev:0,0"], ["--damage", "token"]):
    with pytest.raises(SystemExit):
      attention.main(["--situations", *extra])
    assert "--situations averages over every query of undamaged frames" in capsys.readouterr().err


def test_every_entry_point_is_in_experiments_and_listed():
  """Every `__main__` lives in experiments/ and is in HELP_MODULES; pyproject.toml lists every package."""
  import pathlib
  import tomllib

  root = pathlib.Path(__file__).resolve().parents[2]
  mains = sorted(f"experiments.{p.stem}" for p in (root / "experiments").glob("*.py")
                 if 'if __name__ == "__main__":' in p.read_text())
  assert mains == sorted(HELP_MODULES)
  assert not [str(p) for p in (root / "mfjax").rglob("*.py") if 'if __name__ == "__main__":' in p.read_text()]
  packages = sorted(".".join(p.parent.relative_to(root).parts) for p in (root / "mfjax").rglob("__init__.py"))
  listed = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
  assert sorted(listed) == packages + ["mfjax_experiments"]


@pytest.fixture(scope="module")
def help_outputs():
  result = subprocess.run([sys.executable, "-c", _HELP_SCRIPT, *HELP_MODULES], capture_output=True, text=True,
                          timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("module", HELP_MODULES)
def test_help(module, help_outputs):
  assert help_outputs[module]["code"] == 0 and "usage" in help_outputs[module]["stdout"], help_outputs[module]


def test_closed_loop_help_lists_its_flags(help_outputs):
  text = help_outputs["experiments.closed_loop"]["stdout"]
  for flag in ("--checkpoint", "--agent", "--suite", "--world", "--mask_ratios", "--repeats", "--out_dir", "--gif_routes"):
    assert flag in text


def test_the_config_flags_mean_the_same_in_every_entry_point(help_outputs):
  """No `--preset`: `--config` is a Config preset, `--world` a world preset (with the same choices) everywhere."""
  import pathlib
  import re

  for module, out in help_outputs.items():
    text = out["stdout"]
    assert not re.search(r"--presets?\b", text), module
    if "--world" in text:
      assert "--world {cpu,paper,tiny}" in text, module
    if "--config " in text or "--config {" in text:
      assert "--config {cpu,cpu_2026a,cpu_lowres,paper,tiny}" in text, module
  root = pathlib.Path(__file__).resolve().parents[2]
  for path in (root / "experiments").glob("*.py"):
    assert not re.search(r"""["']--presets?["']""", path.read_text()), path.name
  building = [m for m, out in help_outputs.items() if "--config" in out["stdout"] or "--world" in out["stdout"]]
  assert len(building) >= 18 and all("--set" in help_outputs[m]["stdout"] for m in building), building


def test_the_commands_that_train_or_drive_keep_compiled_programs_and_the_benchmarks_do_not(help_outputs):
  """`--compile_cache` (mfjax.compile_cache) on the training and driving commands; benchmarks time fresh compiles."""
  caching = {m for m, out in help_outputs.items() if "--compile_cache" in out["stdout"]}
  names = ("pretrain", "train", "record_dataset", "closed_loop", "open_loop", "study", "evaluate_expert")
  assert caching == {f"experiments.{name}" for name in names}, caching


def test_preset_specs_name_the_compile_options():
  from experiments.config_flags import preset_specs

  assert preset_specs("cpu_2026a@xla,cpu,cpu@mfjax") == [("cpu_2026a@xla", "cpu_2026a", "xla"), ("cpu", "cpu", "mfjax"),
                                                          ("cpu", "cpu", "mfjax")]
  with pytest.raises(SystemExit, match="cpu@fast: the compile options after '@' must be one of"):
    preset_specs("tiny,cpu@fast")


def test_the_compile_report_sums_its_rows_and_refuses_a_broken_line(tmp_path):
  from experiments.suite_report import format_programs, format_report, read_report

  path = tmp_path / "report.jsonl"
  path.write_text('{"test": "a", "wall_s": 10.0, "compile_s": 6.0, "compiles": 2, "worker": "gw1"}\n'
                  '{"test": "b", "wall_s": 30.0, "cpu_s": 50.0, "worker": "gw0", "trace_s": 1.5, "compile_s": 14.0, '
                  '"compiles": 3, "cache_hits": 1}\n'
                  '{"test": "a", "wall_s": 10.0, "compile_s": 6.0, "compiles": 2, "worker": "gw1"}\n')  # listed twice: once
  text = format_report(read_report(str(path)), top=1)
  assert text.splitlines()[1].endswith("  b") and len(text.splitlines()) == 2 + 1 + 7
  assert "2 tests, 40 s" in text and "per worker: gw0 30 s, gw1 10 s" in text and "compile_s: 20 s (50 %)" in text
  assert "CPU: 50 s (1.25 cores" in text and "compiles: 5, persistent-cache hits: 1" in text
  rows = [{"test": "t/x.py::a", "wall_s": 9.0, "programs": [["jit(step)", 4.0], ["jit(run)", 1.0]]},
          {"test": "t/y.py::b", "wall_s": 9.0, "programs": [["jit(step)", 2.5]]}, {"test": "t/y.py::c", "wall_s": 1.0}]
  assert format_programs(rows, top=1).splitlines()[1:] == ["      6.5        2  jit(step)  (t/x.py: 1, t/y.py: 1)"]
  path.write_text('{"test": "a", "wall_s": 1.0}\n{"test": \n')
  with pytest.raises(ValueError, match="report.jsonl:2 is not a JSON line"):
    read_report(str(path))
