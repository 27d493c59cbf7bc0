"""One writer per run directory: an exclusive lock file held for the run's lifetime.

    with RunLock("runs/tiny_pretrain"):   # RUN/run.lock = {"pid": ..., "host": ..., "started": ...}
      ...                                   # train; a second RunLock on RUN raises RunLockedError

The lock file is created with `os.link` from a fully written temporary file,
so it either does not exist or holds the owner's pid and host (no half-written
lock). A lock whose pid is no longer alive on this host is stale (its run was
killed): it is taken over with a warning. A lock held from another host cannot
be checked and is always refused; delete it by hand once that run is gone.
"""

from __future__ import annotations

import json
import os
import socket
import time
import warnings
from typing import Optional

from mfjax.exceptions import RunLockedError

LOCK_FILE = "run.lock"


def _alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # alive, owned by another user
    return True
  return True


def read_lock(run_dir: str) -> Optional[dict]:
  """The owner record of RUN/run.lock ({'pid', 'host', 'started'}), or None when unlocked."""
  path = os.path.join(run_dir, LOCK_FILE)
  try:
    with open(path) as f:
      owner = json.load(f)
  except FileNotFoundError:
    return None
  except ValueError:
    raise RunLockedError(f"{path} exists but is not a lock record; delete it if no run uses {run_dir}") from None
  if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int) or not isinstance(owner.get("host"), str):
    raise RunLockedError(f"{path} exists but is not a lock record; delete it if no run uses {run_dir}")
  return owner


class RunLock:
  """An exclusive, stale-aware lock on a run directory (see the module docstring)."""

  def __init__(self, run_dir: str):
    self.run_dir = os.path.abspath(run_dir)
    self.path = os.path.join(self.run_dir, LOCK_FILE)
    self.held = False

  def acquire(self) -> "RunLock":
    os.makedirs(self.run_dir, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    tmp = os.path.join(self.run_dir, f".{LOCK_FILE}.{me['pid']}.partial")
    with open(tmp, "w") as f:
      json.dump(me, f)
    try:
      for _ in range(2):
        try:
          os.link(tmp, self.path)
          self.held = True
          return self
        except FileExistsError:
          owner = read_lock(self.run_dir)
          if owner is None:
            continue  # released meanwhile
          if owner["host"] == me["host"] and owner["pid"] == me["pid"]:
            raise RunLockedError(f"{self.run_dir} is already held by this process (pid {me['pid']})") from None
          if owner["host"] == me["host"] and not _alive(owner["pid"]):
            warnings.warn(f"{self.path}: taking over a stale lock of pid {owner['pid']} (no longer running), "
                          f"left since {owner.get('started', '?')}", stacklevel=2)
            os.remove(self.path)
            continue
          raise RunLockedError(
              f"{self.run_dir} is in use by pid {owner['pid']} on host {owner['host']} since "
              f"{owner.get('started', '?')}; wait for that run to end or choose another --out_dir") from None
      raise RunLockedError(f"could not take {self.path}: another process keeps replacing it")
    finally:
      os.remove(tmp)

  def release(self) -> None:
    """Removes the lock file if this process still owns it."""
    if not self.held:
      return
    self.held = False
    try:
      owner = read_lock(self.run_dir)
    except RunLockedError:
      return
    if owner is not None and owner["pid"] == os.getpid() and owner["host"] == socket.gethostname():
      os.remove(self.path)

  def __enter__(self) -> "RunLock":
    return self.acquire()

  def __exit__(self, *exc) -> None:
    self.release()
