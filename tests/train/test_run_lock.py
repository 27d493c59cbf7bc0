"""One writer per run directory: the lock refuses a second writer, names the owner and takes over stale locks."""

import json
import os
import socket
import subprocess
import sys

import pytest

from mfjax.exceptions import RunLockedError
from mfjax.train.run_lock import LOCK_FILE, RunLock, read_lock


def test_a_second_writer_is_refused_and_the_lock_names_its_owner(tmp_path):
  with RunLock(str(tmp_path)):
    owner = read_lock(str(tmp_path))
    assert owner["pid"] == os.getpid() and owner["host"] == socket.gethostname()
    with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
      RunLock(str(tmp_path)).acquire()
  assert not (tmp_path / LOCK_FILE).exists()  # released
  RunLock(str(tmp_path)).acquire().release()  # and free again


def test_a_live_process_on_this_host_holds_the_lock(tmp_path):
  child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
  try:
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": child.pid, "host": socket.gethostname(), "started": "x"}))
    with pytest.raises(RunLockedError, match=f"in use by pid {child.pid} on host {socket.gethostname()}"):
      RunLock(str(tmp_path)).acquire()
  finally:
    child.kill()
    child.wait()
  with pytest.warns(UserWarning, match=f"stale lock of pid {child.pid}"):  # now dead: the lock is stale
    lock = RunLock(str(tmp_path)).acquire()
  assert read_lock(str(tmp_path))["pid"] == os.getpid()
  lock.release()


def test_other_hosts_and_garbage_are_refused_not_taken_over(tmp_path):
  (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 1, "host": "elsewhere", "started": "x"}))
  with pytest.raises(RunLockedError, match="host elsewhere"):
    RunLock(str(tmp_path)).acquire()
  (tmp_path / LOCK_FILE).write_text("{not json")
  with pytest.raises(RunLockedError, match="not a lock record"):
    RunLock(str(tmp_path)).acquire()
  assert (tmp_path / LOCK_FILE).read_text() == "{not json"  # left for a person to judge
  assert not [p for p in os.listdir(tmp_path) if p.endswith(".partial")]
