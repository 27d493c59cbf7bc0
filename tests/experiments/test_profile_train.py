"""`experiments.profile_train`'s kernel accounting on a hand-written HLO module and trace (no compile)."""

import gzip
import json
import os

import pytest

from experiments import profile_train

HLO = """HloModule jit_step, is_scheduled=true

%fused_computation.1 (param_0: f32[4,4]) -> f32[4,4] {
  %param_0 = f32[4,4]{1,0} parameter(0)
  ROOT %transpose.1 = f32[4,4]{1,0} transpose(%param_0), dimensions={1,0}
}

ENTRY %main.2 (p: f32[4,4]) -> (f32[4,4]) {
  %p = f32[4,4]{1,0} parameter(0)
  %transpose_copy_fusion.92 = f32[4,4]{1,0} fusion(%p), kind=kLoop, calls=%fused_computation.1
  %dot.440 = f32[32,128]{1,0} dot(%transpose_copy_fusion.92, %p), lhs_contracting_dims={0}, rhs_contracting_dims={1}, metadata={op_name="jit(step)/transpose(jvp(MaskFuser))/MaskFuser._early_fusion/mbt1/column_encoder/block_0/mlp/Dense_0/transpose" source_file="mfjax/layers/attention.py"}
  %dot.441 = f32[4,4]{1,0} dot(%dot.440, %p), lhs_contracting_dims={1}, rhs_contracting_dims={0}, metadata={op_name="jit(step)/jvp(MaskFuser)/image_stage1/block0/conv2/dot_general" source_file="mfjax/models/backbone.py"}
  %dot.442 = f32[4,4]{1,0} dot(%dot.441, %p), lhs_contracting_dims={1}, rhs_contracting_dims={0}, metadata={op_name="jit(step)/jvp(MaskFuser)/image_stage1/block0/conv3/dot_general" source_file="mfjax/models/backbone.py"}
  ROOT %tuple.3 = (f32[4,4]{1,0}) tuple(%dot.442)
}
"""
# Microseconds per call; the trace holds two updates, and 'transpose.1' (a fusion body) and 'p' are not kernels.
CALL_US = {"transpose_copy_fusion.92": 1000.0, "dot.440": 5000.0, "dot.441": 250.0, "dot.442": 750.0,
           "transpose.1": 9999.0, "p": 9999.0}


@pytest.fixture
def kept_trace(tmp_path):
  (tmp_path / "update.hlo").write_text(HLO)
  (tmp_path / "profile.json").write_text(json.dumps({"preset": "tiny", "batch": 4, "stage": "imitation",
                                                     "repeats": 2, "update_ms": 7.0, "samples_per_s": 571.4,
                                                     "gflop": 0.1, "gflops_per_s": 14.3, "kernels": 4,
                                                     "traced_ms": 7.0, "parts": {}}))
  events = [{"name": name, "ph": "X", "ts": 0, "dur": us} for _ in range(2) for name, us in CALL_US.items()]
  os.makedirs(tmp_path / "plugins" / "profile" / "run")
  with gzip.open(tmp_path / "plugins" / "profile" / "run" / "host.perfetto.json.gz", "wt") as f:
    json.dump({"traceEvents": events + [{"name": "dot.440", "ph": "M"}]}, f)  # an event without 'dur' is skipped
  return str(tmp_path)


def test_kernels_are_charged_per_update_to_kind_module_and_part(kept_trace):
  row, kernels = profile_train.from_trace(kept_trace)
  assert row["repeats"] == 2
  assert [k["name"] for k in kernels] == ["dot.440", "transpose_copy_fusion.92", "dot.442", "dot.441"]
  assert [k["ms"] for k in kernels] == [5.0, 1.0, 0.75, 0.25]
  first = kernels[0]
  assert (first["kind"], first["opcode"], first["shape"], first["part"]) == ("dot", "dot", "f32[32,128]{1,0}", "MBT")
  assert profile_train.totals(kernels, lambda k: k["kind"]) == [("dot", 6.0, 3), ("transpose_copy_fusion", 1.0, 1)]
  modules = profile_train.totals(kernels, lambda k: profile_train.module_of(k["op_name"]))
  assert modules == [("bwd mbt1/column_encoder", 5.0, 1), ("", 1.0, 1), ("fwd image_stage1/block0", 1.0, 2)]
  assert profile_train.module_of(kernels[0]["op_name"], depth=4) == "bwd mbt1/column_encoder/block_0/mlp"
  parts = profile_train.part_table(kernels)
  assert parts == {"MBT": {"ms": 5.0, "kernels": 1}, "other": {"ms": 1.0, "kernels": 1},
                   "trunks": {"ms": 1.0, "kernels": 2}}
  assert list(parts) == ["MBT", "other", "trunks"]


def test_the_cli_prints_a_kept_trace_and_refuses_a_directory_without_one(kept_trace, tmp_path_factory, capsys):
  profile_train.main(["--from_trace", kept_trace, "--top", "2"])
  out = capsys.readouterr().out
  assert "tiny batch 4 imitation: update 7 ms (median of 2)" in out
  assert "| 5.0 | dot | dot | f32[32,128]{1,0} |" in out and "| 0.75 | dot |" not in out  # the 2 slowest only
  assert "| dot | 6.0 | 86 % | 3 |" in out
  empty = str(tmp_path_factory.mktemp("empty"))
  with pytest.raises(SystemExit, match="profile.json"):
    profile_train.main(["--from_trace", empty])
