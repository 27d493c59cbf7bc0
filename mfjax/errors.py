"""How a command reports the errors its user can cause: one line on stderr and an exit code, not a traceback.

    sys.exit(one_line_errors(main, "python -m experiments.closed_loop"))

Exit codes: 0 done; an error's own `exit_code` where it has one (training's
non-finite loss 3, a stop by signal 130 / 143); 130 on Ctrl-C; 2 a bad
argument or config field; 1 any other expected error (a missing or corrupted
file, a checkpoint of another config). Other exceptions (bugs) keep their
traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from mfjax.exceptions import CheckpointMismatchError, ConfigError, IntegrityError

# The errors any command reports in one line; commands add their own (`one_line_errors(expected=...)`).
USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, CheckpointMismatchError, IntegrityError, FileNotFoundError,
                                                 FileExistsError, KeyboardInterrupt)


def exit_code(error: BaseException) -> int:
  """The process exit code of an error that ends a command (see the module docstring)."""
  code = getattr(error, "exit_code", None)
  if isinstance(code, int):
    return code
  if isinstance(error, KeyboardInterrupt):
    return 130
  if isinstance(error, ConfigError):
    return 2
  return 1


def one_line_errors(command: Callable[[], object], prog: str, expected: tuple[type[BaseException], ...] = (),
                    stopped: tuple[type[BaseException], ...] = ()) -> int:
  """Runs `command()`; returns 0, or prints `prog: error: <first line>` for an expected error and returns its code.

  Expected are `USER_ERRORS` and `expected`; KeyboardInterrupt and the
  `stopped` kinds print `prog: stopped: ...` instead.
  """
  try:
    command()
  except USER_ERRORS + expected as error:
    text = str(error).splitlines()[0] if str(error) else type(error).__name__
    kind = "stopped" if isinstance(error, (KeyboardInterrupt,) + stopped) else "error"
    print(f"{prog}: {kind}: {text}", file=sys.stderr)
    return exit_code(error)
  return 0
