"""The errors a user of mfjax can cause, in one module that imports nothing from mfjax (stdlib only).

Each message names what is wrong (the field, the file, the step), so that a
command can report it in one line (`mfjax.errors.one_line_errors`). An error
with an `exit_code` attribute ends a command with that code.

  ConfigError               a config field or an override that cannot work (exit 2)
    WorldConfigError        ... in the world section (`mfjax.configs.world`)
    ControllerConfigError   ... in the controller section (`mfjax.configs.controller`)
    StudyError              ... in a study file (`mfjax.study.spec`)
  CheckpointMismatchError   a checkpoint of another config or stage than the one asked for
  IntegrityError            a saved file missing or changed since its checksum was written
  DatasetError              a dataset shard that cannot be trained on
  SuiteError                a route suite that cannot be resolved on a world
  CellRecordError           a study cell's result file that exists but cannot be used
  ComplexityRecordError     a committed complexity record that cannot be used
  RunLockedError            a run directory held by another live process
  NonFiniteError            training produced a NaN or inf (exit 3)
  TrainingInterrupted       a run stopped on a signal after its final checkpoint (exit 130 / 143)
"""

from __future__ import annotations

import signal

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + signal number, as shells report them


class ConfigError(ValueError):
  """A config field has a value that cannot work; the message names it."""


class WorldConfigError(ConfigError):
  """A world config field has a value that cannot work; the message names it."""


class ControllerConfigError(ConfigError):
  """A controller config field has a value that cannot work; the message names it."""


class CheckpointMismatchError(ValueError):
  """A checkpoint belongs to another config or stage than the one asked for; the message names the fields."""


class IntegrityError(ValueError):
  """A saved file is missing, or its bytes differ from the checksum written with it; the message names it."""


class DatasetError(ValueError):
  """A dataset shard cannot be trained on; the message names the shard and the field."""


class StudyError(ConfigError):
  """A study file that cannot be run as written; the message names the file and field."""


class CellRecordError(ValueError):
  """A study cell's result file exists but cannot be used; the message names it."""


class ComplexityRecordError(ValueError):
  """A committed complexity record (`results/complexity/<preset>.json`) cannot be used; the message names it."""


class SuiteError(ValueError):
  """A suite cannot be resolved on a world (bad name, too few routes); the message names it."""


class RunLockedError(RuntimeError):
  """Another live process holds the run directory; the message names it."""


class NonFiniteError(FloatingPointError):
  """Training produced a NaN or inf; the message names the step, the terms and the last finite checkpoint."""

  exit_code = 3


class TrainingInterrupted(Exception):
  """The run stopped on a signal after saving a final checkpoint; `exit_code` is 130 (SIGINT) or 143 (SIGTERM)."""

  def __init__(self, message: str, signum: int):
    super().__init__(message)
    self.signum = signum
    self.exit_code = EXIT_CODES.get(signum, 128 + int(signum))
