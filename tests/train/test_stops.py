"""Early stops: a non-finite step is never saved and is named; SIGINT/SIGTERM finish the step and save.

The loop runs on a stand-in source (a few numbers, no model), so nothing
is compiled; the real update's 'finite' flag is checked in test_loop.py.
"""

import math
import os
import signal

import flax.struct
import jax
import jax.numpy as jnp
import pytest

from mfjax.configs import ConfigError, get_config
from mfjax.train.checkpoint import Checkpointer
from mfjax.train.loop import train_loop
from mfjax.train.metrics import MetricsWriter, read_metrics
from mfjax.train.step import all_finite
from mfjax.exceptions import NonFiniteError, TrainingInterrupted
from mfjax.train.stops import first_non_finite


@flax.struct.dataclass
class _State:
  step: jax.Array
  w: jax.Array


class _Source:
  """w doubles each step; `bad_at` makes the loss NaN from that step on; `on_step` runs inside advance()."""

  steps_per_call, frames_per_call = 1, 0

  def __init__(self, bad_at=None, on_step=None):
    self.state = _State(step=jnp.zeros((), jnp.int32), w=jnp.ones(3))
    self.bad_at, self.on_step = bad_at, on_step

  def advance(self):
    step = int(self.state.step) + 1
    w = self.state.w * 2
    if self.bad_at is not None and step >= self.bad_at:
      w = w.at[0].set(jnp.nan)
    self.state = _State(step=jnp.asarray(step, jnp.int32), w=w)
    if self.on_step:
      self.on_step(step)
    return {"total": jnp.sum(w), "grad_norm": jnp.float32(1.0), "finite": all_finite(w)}

  def save(self, checkpointer, step):
    checkpointer.save(step, self.state, force=True)


@pytest.fixture(scope="module")
def train():
  return get_config("tiny", overrides=["train.steps=6", "train.log_every=5", "train.checkpoint_every=2"]).train


def _loop(tmp_path, train, source):
  config = get_config("tiny")
  checkpointer = Checkpointer(str(tmp_path), config, stage="pretrain")
  try:
    return train_loop(source, checkpointer, MetricsWriter(str(tmp_path)), train, train.steps, progress=False)
  finally:
    checkpointer.close()


def _steps(tmp_path):
  return sorted(int(p) for p in os.listdir(tmp_path / "checkpoints") if p.isdigit())


def test_one_flag_per_tree_and_the_first_bad_step_with_its_terms():
  assert float(all_finite({"a": jnp.ones(3), "n": jnp.arange(3)})) == 1.0
  assert float(all_finite({"a": jnp.ones(3), "b": jnp.array([1.0, jnp.inf])})) == 0.0
  history = [(1, {"total": 1.0, "finite": 1.0}), (2, {"total": math.nan, "depth": 2.0, "finite": 0.0}),
             (3, {"total": math.nan, "finite": 0.0})]
  assert first_non_finite(history) == (2, ["total"])
  assert first_non_finite([(5, {"total": 1.0, "finite": 0.0})]) == (5, ["params or optimizer state after the update"])
  assert first_non_finite(history[:1]) is None


def test_a_non_finite_step_stops_the_run_before_it_is_saved(tmp_path, train):
  with pytest.raises(NonFiniteError, match=r"step 3: non-finite total; .*last finite checkpoint is step 2"):
    _loop(tmp_path, train, _Source(bad_at=3))
  assert _steps(tmp_path) == [2]  # the check at step 4 (a save point) refused to save the NaN state
  rows = read_metrics(str(tmp_path / "metrics.jsonl"))
  assert rows[-1]["step"] == 3 and math.isnan(rows[-1]["total"]) and rows[-1]["finite"] == 0.0
  assert not (tmp_path / "run.lock").exists()


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_finishes_the_step_saves_and_exits_with_its_code(tmp_path, train, signum, code):
  before = signal.getsignal(signum)  # SIG_IGN for SIGINT in a pytest-xdist worker
  source = _Source(on_step=lambda step: step == 3 and os.kill(os.getpid(), signum))
  with pytest.raises(TrainingInterrupted, match=f"stopped by {signal.Signals(signum).name} after step 3") as error:
    _loop(tmp_path, train, source)
  assert error.value.exit_code == code
  assert _steps(tmp_path) == [2, 3] and (tmp_path / "checkpoints" / "3" / "sha256.json").exists()
  assert signal.getsignal(signum) == before  # handlers restored


def test_a_signal_during_the_last_step_saves_the_finished_run_and_still_stops_its_caller(tmp_path, train):
  """A runner of several stages (the study runner) must not go on to the next stage after a SIGTERM."""
  source = _Source(on_step=lambda step: step == train.steps and os.kill(os.getpid(), signal.SIGTERM))
  with pytest.raises(TrainingInterrupted, match=f"stopped by SIGTERM after step {train.steps}, the run's last"):
    _loop(tmp_path, train, source)
  assert _steps(tmp_path)[-1] == 6 and (tmp_path / "checkpoints" / "6" / "sha256.json").exists()


def test_a_second_ctrl_c_interrupts_at_once(tmp_path, train):
  def twice(step):
    if step == 1:
      os.kill(os.getpid(), signal.SIGINT)
      os.kill(os.getpid(), signal.SIGINT)

  with pytest.raises(KeyboardInterrupt):
    _loop(tmp_path, train, _Source(on_step=twice))
  assert not (tmp_path / "run.lock").exists()


@pytest.mark.parametrize("value", ["1e999", "0.0", "-0.001"])
def test_learning_rates_that_cannot_train_are_refused(value):
  with pytest.raises(ConfigError, match="optimizer.learning_rate must be finite and > 0"):
    get_config("tiny", overrides=[f"optimizer.learning_rate={value}"]).validate()
