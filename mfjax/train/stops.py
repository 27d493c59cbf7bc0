"""Why a training run stops before its last step: a non-finite value, or SIGINT / SIGTERM.

* Non-finite: the update returns `metrics['finite']` (1.0 when the loss
  terms, the gradients and the new params and optimizer state are all finite,
  reduced to one scalar inside the compiled step). The loop keeps each call's
  metrics on the device and reads them only when it logs or saves, so the
  check costs no extra host sync; `first_non_finite` names the first bad step
  and the terms that went bad, and the run raises `mfjax.exceptions.NonFiniteError` before
  saving that state.
* Signals: `StopSignals` turns the first SIGINT or SIGTERM into a request
  the loop sees after the current step (it then saves a final checkpoint,
  waits for the async saves and raises `mfjax.exceptions.TrainingInterrupted`); a second one
  of the same kind interrupts at once (KeyboardInterrupt / the default).
"""

from __future__ import annotations

import math
import signal
import threading
from typing import Any, Optional


def first_non_finite(history: list[tuple[int, dict]]) -> Optional[tuple[int, list[str]]]:
  """(step, bad terms) of the first entry whose 'finite' flag is not 1, or None.

  `history` is [(step after the call, host metrics)]. The bad terms are the
  metrics that are themselves NaN or inf; when all are finite the flag was
  raised by the update itself ('params or optimizer state').
  """
  for step, metrics in history:
    flag = float(metrics.get("finite", 1.0))
    if flag != 1.0:
      bad = [name for name, value in metrics.items() if name != "finite" and not math.isfinite(float(value))]
      return step, bad or ["params or optimizer state after the update"]
  return None


class StopSignals:
  """Context manager: the first SIGINT/SIGTERM sets `.signum` instead of killing the process.

  Only the main thread can install handlers; elsewhere it does nothing and
  `.signum` stays None.
  """

  def __init__(self, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)):
    self.signals = signals
    self.signum: Optional[int] = None
    self._previous: dict[int, Any] = {}

  def _handle(self, signum, frame) -> None:
    if self.signum == signum:  # the second of the same kind: stop now
      signal.signal(signum, self._previous.get(signum, signal.SIG_DFL))
      if signum == signal.SIGINT:
        raise KeyboardInterrupt
      signal.raise_signal(signum)
      return
    self.signum = signum

  def __enter__(self) -> "StopSignals":
    if threading.current_thread() is threading.main_thread():
      for signum in self.signals:
        self._previous[signum] = signal.signal(signum, self._handle)
    return self

  def __exit__(self, *exc) -> None:
    for signum, handler in self._previous.items():
      signal.signal(signum, handler)
    self._previous = {}
