"""Exported driving models carry sha256 checksums: the shipped one matches them, changed bytes are refused by name."""

import hashlib
import json
import os
import shutil

import pytest

from mfjax.checkpoints import EMBEDDED_MODEL, MODEL_FILES, load_driving_model
from mfjax.exceptions import IntegrityError
from mfjax.integrity import CHECKSUMS, verify_checksums

pytestmark = pytest.mark.skipif(not os.path.exists(os.path.join(EMBEDDED_MODEL, "params.msgpack")),
                                reason="no embedded model in this checkout")


def test_the_embedded_model_matches_its_checksum_file():
  sums = json.loads(open(os.path.join(EMBEDDED_MODEL, CHECKSUMS)).read())["sha256"]
  assert sorted(sums) == sorted(MODEL_FILES)
  for name, digest in sums.items():  # an independent recount, whole-file hashlib
    assert hashlib.sha256(open(os.path.join(EMBEDDED_MODEL, name), "rb").read()).hexdigest() == digest
  assert verify_checksums(EMBEDDED_MODEL) == len(MODEL_FILES)


def test_garbled_bytes_of_the_same_length_are_refused_naming_the_file(tmp_path):
  copy = tmp_path / "model"
  shutil.copytree(EMBEDDED_MODEL, copy)
  path = copy / "params.msgpack"
  data = bytearray(path.read_bytes())
  middle = len(data) // 2
  data[middle : middle + 50] = bytes(b ^ 0x5A for b in data[middle : middle + 50])
  path.write_bytes(bytes(data))
  with pytest.raises(IntegrityError, match="params.msgpack is corrupted"):
    load_driving_model(str(copy))
  os.remove(copy / "meta.json")
  with pytest.raises(FileNotFoundError, match="lacks meta.json"):
    load_driving_model(str(copy))
