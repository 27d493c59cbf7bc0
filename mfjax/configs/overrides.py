"""Dotted command-line overrides for frozen config dataclasses.

`apply_overrides(config, ["model.vit_layers=2", "loss.bev=0.5"])` returns a
new config. Every section of the tree is reached the same way, the world and
the controller included (`world.traffic.num_vehicles=32`,
`world.expert.cruise_speed=6.0`, `controller.turn_kp=1.0`). Values are
Python literals (`2`, `0.5`, `'mbt'`, `(25, 13)`, `True`); a bare word is
taken as a string. The new value must have the type of the old one (ints are
accepted for floats, lists for tuples). A whole section is not a value: a
world preset is picked with `get_config(..., world=NAME)` (`--world NAME`).
"""

from __future__ import annotations

import ast
import dataclasses
from collections.abc import Sequence
from typing import Any, Optional, TypeVar

from mfjax.exceptions import ConfigError

T = TypeVar("T")


def _parse_value(text: str) -> Any:
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text  # a bare word such as mbt


def _coerce(path: str, old: Any, new: Any) -> Any:
  if isinstance(old, bool):
    if not isinstance(new, bool):
      raise ConfigError(f"override {path}: expected True or False, got {new!r}")
    return new
  if isinstance(old, float) and isinstance(new, int) and not isinstance(new, bool):
    return float(new)
  if isinstance(old, tuple) and isinstance(new, (list, tuple)):
    if len(old) and len(new) != len(old):
      raise ConfigError(f"override {path}: expected {len(old)} values like {old!r}, got {new!r}")
    return tuple(_coerce(f"{path}[{i}]", o, n) for i, (o, n) in enumerate(zip(old, new))) if len(old) else tuple(new)
  if type(new) is not type(old):
    raise ConfigError(f"override {path}: expected a {type(old).__name__} like {old!r}, got {new!r}")
  return new


def _replace(node: Any, keys: list[str], value: Any, path: str) -> Any:
  if not dataclasses.is_dataclass(node):
    raise ConfigError(f"override {path}: {type(node).__name__} has no fields")
  names = {field.name for field in dataclasses.fields(node)}
  head = keys[0]
  if head not in names:
    raise ConfigError(f"override {path}: {type(node).__name__} has no field {head!r}; fields are {sorted(names)}"
                      + _nested_hint(node, head, path, keys))
  old = getattr(node, head)
  if len(keys) == 1:
    if dataclasses.is_dataclass(old):
      pick = "; pick a world preset with --world NAME (get_config(..., world=NAME))" if head == "world" else ""
      raise ConfigError(f"override {path}: {head!r} is a section; set one of its fields{pick}")
    new = _coerce(path, old, value)
  else:
    new = _replace(old, keys[1:], value, path)
  return dataclasses.replace(node, **{head: new})


def _nested_hint(node: Any, name: str, path: str, keys: list[str]) -> str:
  """' (did you mean world.traffic.num_vehicles?)' when `name` is a field of one of `node`'s sections."""
  prefix = path[:len(path) - len(".".join(keys))]
  found = [f"{prefix}{field.name}.{name}" for field in dataclasses.fields(node)
           if dataclasses.is_dataclass(getattr(node, field.name))
           and name in {f.name for f in dataclasses.fields(getattr(node, field.name))}]
  return f" (did you mean {' or '.join(found)}?)" if found else ""


def apply_overrides(config: T, overrides: Sequence[str], sections: Optional[Sequence[str]] = None) -> T:
  """Returns `config` with each `section.field=value` in `overrides` applied.

  `sections`, when given, are the only top-level sections an override may
  change (a loaded model's network is fixed by its params, but its world and
  controller are not: `sections=('world', 'controller')`); any other raises
  ConfigError naming the override.
  """
  for item in overrides:
    if "=" not in item:
      raise ConfigError(f"override {item!r} must look like section.field=value")
    path, text = item.split("=", 1)
    path = path.strip()
    if path.startswith("--"):
      path = path[2:]
    if sections is not None and path.split(".")[0] not in sections:
      raise ConfigError(f"override {path}: only the {', '.join(sections)} section(s) can be set here "
                        f"(the rest of the config comes from the model)")
    config = _replace(config, path.split("."), _parse_value(text.strip()), path)
  return config
