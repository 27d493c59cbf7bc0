"""Keeps optional-backend noise off the user's terminal.

MuJoCo's `mujoco.mjx.warp` (imported by brax) prints "Failed to import warp"
and "Failed to import mujoco_warp" to stdout when the optional NVIDIA Warp
backend is absent, which it always is here. `install()` adds an import hook
that runs that one module with its stdout captured and passes on any other
line it prints; nothing else is touched and nothing is imported early.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import sys

NOISY_MODULES = ("mujoco.mjx.warp",)
NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")


class _QuietLoader(importlib.abc.Loader):
  def __init__(self, loader):
    self.loader = loader

  def create_module(self, spec):
    return self.loader.create_module(spec)

  def exec_module(self, module):
    captured = io.StringIO()
    try:
      with contextlib.redirect_stdout(captured):
        self.loader.exec_module(module)
    finally:
      kept = [line for line in captured.getvalue().splitlines() if not line.startswith(NOISE)]
      if kept:
        print("\n".join(kept))


class _QuietFinder(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path, target=None):
    if name not in NOISY_MODULES:
      return None
    spec = importlib.machinery.PathFinder.find_spec(name, path)
    if spec is not None and spec.loader is not None:
      spec.loader = _QuietLoader(spec.loader)
    return spec


def install() -> None:
  """Adds the hook once (idempotent)."""
  if not any(isinstance(finder, _QuietFinder) for finder in sys.meta_path):
    sys.meta_path.insert(0, _QuietFinder())
