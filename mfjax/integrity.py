"""Checksums of saved files: a `sha256.json` beside them, written after the files and verified before use.

    write_checksums(directory)             # {relative path: sha256 hex} of every file under it
    verify_checksums(directory)            # IntegrityError naming the first file that differs or is missing
    verify_checksums(directory, ["state"]) # only the files under these sub-paths (and the top-level files)

The manifest covers every regular file under the directory except itself, so
a flipped byte anywhere (orbax's array chunks, params.msgpack, a dataset
shard) is reported with the file's name instead of loading silently.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from typing import Optional

from mfjax.exceptions import IntegrityError

CHECKSUMS = "sha256.json"
_CHUNK = 1 << 20  # bytes read at a time


def sha256_file(path: str) -> str:
  """The hex sha256 of a file's bytes."""
  digest = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(_CHUNK), b""):
      digest.update(chunk)
  return digest.hexdigest()


def list_files(directory: str) -> list[str]:
  """Relative paths (with '/') of every regular file under `directory`, sorted, without the manifest."""
  found = []
  for root, _, names in os.walk(directory):
    for name in names:
      path = os.path.relpath(os.path.join(root, name), directory).replace(os.sep, "/")
      if path != CHECKSUMS and os.path.isfile(os.path.join(root, name)):
        found.append(path)
  return sorted(found)


def write_json_atomic(path: str, data) -> None:
  """Writes JSON to `path` through a temporary name and a rename, so readers see the old or the new file."""
  tmp = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)}.{os.getpid()}.partial")
  with open(tmp, "w") as f:
    json.dump(data, f, indent=2)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def write_new_json(path: str, data, indent: int = 1) -> None:
  """Writes JSON to `path` only if no file is there: a complete temporary file, then a hard link (which fails if
  PATH exists), so a reader sees no file or the whole one, and nothing is ever overwritten (FileExistsError)."""
  directory = os.path.dirname(path) or "."
  os.makedirs(directory, exist_ok=True)
  tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}.partial")
  with open(tmp, "w") as f:
    json.dump(data, f, indent=indent)
    f.flush()
    os.fsync(f.fileno())
  try:
    os.link(tmp, path)
  except FileExistsError:
    raise FileExistsError(f"{path} exists; results are never overwritten") from None
  finally:
    os.unlink(tmp)


def write_checksums(directory: str, files: Optional[Sequence[str]] = None) -> dict[str, str]:
  """Writes DIRECTORY/sha256.json for `files` (relative paths; default every file) and returns it."""
  files = list_files(directory) if files is None else sorted(files)
  sums = {name: sha256_file(os.path.join(directory, name)) for name in files}
  write_json_atomic(os.path.join(directory, CHECKSUMS), {"sha256": sums})
  return sums


def read_checksums(directory: str) -> Optional[dict[str, str]]:
  """The {relative path: sha256} manifest of `directory`, or None when it has none."""
  path = os.path.join(directory, CHECKSUMS)
  if not os.path.exists(path):
    return None
  try:
    with open(path) as f:
      sums = json.load(f)["sha256"]
  except (ValueError, KeyError, TypeError) as error:
    raise IntegrityError(f"{path} is not a checksum manifest ({error})") from None
  if not isinstance(sums, dict):
    raise IntegrityError(f"{path} is not a checksum manifest (no 'sha256' table)")
  return sums


def verify_checksums(directory: str, under: Optional[Sequence[str]] = None) -> int:
  """Checks the files listed in DIRECTORY/sha256.json; returns how many were checked.

  With `under`, only files at the top level or below one of those relative
  sub-paths are hashed (e.g. the `state` item of a checkpoint, not its replay
  ring). Raises IntegrityError naming the file when one is missing or differs,
  and FileNotFoundError when there is no manifest.
  """
  sums = read_checksums(directory)
  if sums is None:
    raise FileNotFoundError(f"{os.path.join(directory, CHECKSUMS)} not found")
  prefixes = None if under is None else tuple(p.rstrip("/") + "/" for p in under)
  checked = 0
  for name, expected in sums.items():
    if prefixes is not None and "/" in name and not name.startswith(prefixes):
      continue
    path = os.path.join(directory, name)
    if not os.path.isfile(path):
      raise IntegrityError(f"{path} is missing (listed in {CHECKSUMS})")
    if sha256_file(path) != expected:
      raise IntegrityError(f"{path} is corrupted: its sha256 differs from the one written with it in {CHECKSUMS}")
    checked += 1
  return checked
