"""One config tree: the world and the controller are sections of `Config`, reached by dotted overrides.

Also: configs saved before those sections existed load (and resume) as their upgraded form, and the
error classes live in a module that imports nothing from mfjax.
"""

import ast
import dataclasses
import json
import os
import subprocess
import sys

import pytest

from mfjax.configs import (PRESETS, WORLD_PRESETS, Config, ConfigError, ControllerConfig, apply_overrides,
                           config_differences, config_from_dict, config_to_dict, evaluation_config, get_config,
                           get_world_config, upgrade_config_dict)

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _old_layout(config: Config) -> dict:
  """`config` as a run saved it before the world and controller sections: `rollout.world` names the preset."""
  data = config_to_dict(config)
  data["rollout"]["world"] = data.pop("world")["name"]
  del data["controller"]
  return data


def test_every_preset_drives_in_the_world_it_always_did():
  expected = {"paper": "paper", "cpu": "cpu", "cpu_lowres": "cpu", "cpu_2026a": "cpu", "tiny": "tiny"}
  assert set(expected) == set(PRESETS)
  for name, world in expected.items():
    config = get_config(name)
    assert config.world == WORLD_PRESETS[world] == get_world_config(world), name
    assert config.controller == ControllerConfig()
  assert Config().world == WORLD_PRESETS["paper"]  # the old rollout.world default
  assert not hasattr(get_config("tiny").rollout, "world")


def test_dotted_overrides_reach_world_and_controller_fields():
  config = get_config("tiny", overrides=["world.traffic.num_vehicles=3", "world.expert.cruise_speed=6",
                                         "world.num_towns=3", "controller.turn_kp=1.0", "controller.speed_n=10"])
  assert config.world.traffic.num_vehicles == 3 and config.world.expert.cruise_speed == 6.0
  assert config.world.num_towns == 3 and config.world.name == "tiny"
  assert (config.controller.turn_kp, config.controller.speed_n) == (1.0, 10)
  assert hash(config) == hash(get_config("tiny", overrides=["world.traffic.num_vehicles=3", "world.expert.cruise_speed=6",
                                                            "world.num_towns=3", "controller.turn_kp=1.0",
                                                            "controller.speed_n=10"]))
  assert config_from_dict(json.loads(json.dumps(config_to_dict(config)))) == config


def test_a_world_preset_replaces_the_whole_section_before_the_overrides():
  config = get_config("cpu", world="tiny", overrides=["world.traffic.num_pedestrians=2"])
  assert config.world == dataclasses.replace(WORLD_PRESETS["tiny"],
                                             traffic=dataclasses.replace(WORLD_PRESETS["tiny"].traffic, num_pedestrians=2))
  assert config.model == get_config("cpu").model
  with pytest.raises(ConfigError, match="unknown world config 'huge'"):
    get_config("cpu", world="huge")


@pytest.mark.parametrize("override, message", [
    ("world=tiny", "'world' is a section; set one of its fields; pick a world preset with --world NAME"),
    ("controller=1", "'controller' is a section"),
    ("world.num_vehicles=3", r"no field 'num_vehicles'.*did you mean world\.traffic\.num_vehicles\?"),
    ("world.traffic.num_vehicles=0", "traffic: need at least one vehicle"),
    ("world.num_eval_towns=2", "num_eval_towns"),
    ("controller.turn_n=0", "controller: turn_n/speed_n must be >= 1"),
    ("controller.turn_kp=fast", "expected a float"),
])
def test_bad_world_and_controller_overrides_name_the_problem(override, message):
  with pytest.raises(ConfigError, match=message):
    get_config("tiny", overrides=[override])


def test_an_evaluation_changes_only_the_world_and_the_controller_of_a_model():
  model = get_config("tiny", overrides=["model.vit_layers=3"])
  config = evaluation_config(model, "cpu", ["world.traffic.num_vehicles=5", "controller.turn_kp=1.0"])
  assert config.world.name == "cpu" and config.world.traffic.num_vehicles == 5 and config.controller.turn_kp == 1.0
  assert dataclasses.replace(config, world=model.world, controller=model.controller) == model
  assert evaluation_config(model) == model  # no world, no overrides: the model's own
  with pytest.raises(ConfigError, match="override model.vit_layers: only the world, controller section"):
    evaluation_config(model, "cpu", ["model.vit_layers=2"])
  with pytest.raises(ConfigError, match="override controller.turn_kp: only the world section"):
    evaluation_config(model, None, ["controller.turn_kp=1.0"], sections=("world",))


def test_the_env_and_the_agents_built_from_a_config_see_its_world_and_controller():
  from mfjax.agents import ModelDriver
  from mfjax.eval import model_agent
  from mfjax.eval.closed_loop import agent_description
  from mfjax.train.driving import DrivingWorld

  config = get_config("tiny", overrides=["world.traffic.num_vehicles=3", "world.traffic.num_pedestrians=2",
                                         "controller.turn_kp=1.0", "controller.clip_throttle=0.5"])
  world = DrivingWorld(config)
  assert world.world_config == config.world and world.env.unwrapped.config.traffic.num_vehicles == 3
  assert world.controller_config == dataclasses.replace(config.controller, action_repeat=config.rollout.action_repeat)
  assert world.behaviour.driver.controller.turn_kp == 1.0
  agent = model_agent(config, params=None)
  assert agent.controller == config.controller and ModelDriver(config).controller.clip_throttle == 0.5
  assert agent_description(agent)["controller"]["turn_kp"] == 1.0
  import jax

  state = jax.eval_shape(world.env.unwrapped.reset, jax.random.PRNGKey(0))  # traced, not compiled
  assert state.pipeline_state.vehicles.speed.shape == (3,) and state.pipeline_state.pedestrians.speed.shape == (2,)


def test_a_saved_run_of_the_earlier_layout_loads_as_its_upgraded_form():
  config = get_config("tiny")
  old = _old_layout(config)
  assert "world" not in old and old["rollout"]["world"] == "tiny"
  assert upgrade_config_dict(old) == config_to_dict(config) and "world" not in old  # the input is not changed
  assert config_differences(upgrade_config_dict(old), config_to_dict(config)) == []
  assert config_from_dict(old) == config
  assert upgrade_config_dict(config_to_dict(config)) == config_to_dict(config)
  no_world = json.loads(json.dumps(old))
  del no_world["rollout"]["world"]  # the field's default was 'paper'
  assert config_from_dict(no_world).world == WORLD_PRESETS["paper"]
  old["rollout"]["world"] = "nope"
  with pytest.raises(ConfigError, match=r"rollout.world='nope' is not a world preset; choose one of \['cpu', 'paper', 'tiny'\]"):
    config_from_dict(old)


def test_unknown_fields_still_raise_naming_the_field():
  data = config_to_dict(get_config("tiny"))
  data["world"]["traffic"]["num_vehicle"] = 3
  with pytest.raises(ConfigError, match="unknown config field.*world.traffic.num_vehicle"):
    config_from_dict(data)
  data = config_to_dict(get_config("tiny"))
  data["controller"]["turn_k"] = 1.0
  with pytest.raises(ConfigError, match="controller.turn_k"):
    config_from_dict(data)
  data = config_to_dict(get_config("tiny"))
  data["rollout"]["world"] = "tiny"  # the old field beside the new section
  with pytest.raises(ConfigError, match="rollout.world"):
    config_from_dict(data)


def test_the_shipped_models_load_with_their_presets_world_and_the_default_controller():
  from mfjax.checkpoints import EMBEDDED_MODEL

  assets = os.path.dirname(EMBEDDED_MODEL)
  for directory, preset in ((EMBEDDED_MODEL, "cpu_lowres"), (os.path.join(assets, "cpu_imitation"), "cpu"),
                            (os.path.join(assets, "cpu_2026a_imitation"), "cpu_2026a")):
    path = os.path.join(directory, "config.json")
    if not os.path.exists(path):
      pytest.skip("no embedded models in this checkout")
    with open(path) as f:
      saved = json.load(f)
    if preset == "cpu_lowres":  # exported with today's layout: the world is a section of its own
      assert saved["world"]["name"] == "cpu" and "world" not in saved["rollout"]
    else:  # the earlier layout, never rewritten
      assert "world" not in saved and saved["rollout"]["world"] == "cpu"
    config = config_from_dict(saved)
    assert config.world == get_config(preset).world == WORLD_PRESETS["cpu"]
    assert config.controller == ControllerConfig()


def test_a_run_saved_in_the_earlier_layout_resumes_without_a_difference(tmp_path, monkeypatch):
  import jax.numpy as jnp

  import mfjax.train.checkpoint as checkpoint
  from mfjax.checkpoints import run_info
  from mfjax.exceptions import CheckpointMismatchError

  config = get_config("tiny")
  state = {"params": {"w": jnp.ones((2,))}, "step": jnp.zeros((), jnp.int32)}
  with monkeypatch.context() as patch:
    patch.setattr(checkpoint, "config_to_dict", _old_layout)  # the writer of the earlier layout
    saver = checkpoint.Checkpointer(str(tmp_path), config, stage="pretrain")
    saver.save(2, state, force=True)
    saver.close()
  assert "world" not in json.loads((tmp_path / "config.json").read_text())
  assert run_info(str(tmp_path)) == (config, "pretrain", 2)
  resumed = checkpoint.Checkpointer(str(tmp_path), config, resume=True, stage="pretrain")
  assert resumed.resume_step == 2
  resumed.save(4, state, force=True)  # the new layout in the step, the earlier one in config.json
  resumed.close()
  assert run_info(str(tmp_path)) == (config, "pretrain", 4)
  other = get_config("tiny", overrides=["world.traffic.num_vehicles=3"])
  with pytest.raises(CheckpointMismatchError, match="world.traffic.num_vehicles: 6 -> 3"):
    checkpoint.Checkpointer(str(tmp_path), other, resume=True, stage="pretrain")


def test_the_error_module_imports_nothing_from_mfjax():
  path = os.path.join(REPO, "mfjax", "exceptions.py")
  tree = ast.parse(open(path).read())
  imported = [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names]
  imported += [node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
  assert imported and all(name.split(".")[0] in sys.stdlib_module_names | {"__future__"} for name in imported), imported
  script = ("import sys, mfjax.exceptions, mfjax.configs, mfjax.errors; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'brax', 'numpy')))")
  out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
  assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr  # configs and errors stay light


def test_every_error_class_is_the_neutral_modules():
  import mfjax.checkpoints
  import mfjax.control
  import mfjax.exceptions as exceptions
  import mfjax.integrity
  import mfjax.train.dataset
  import mfjax.train.run_lock

  assert mfjax.checkpoints.CheckpointMismatchError is exceptions.CheckpointMismatchError
  assert mfjax.integrity.IntegrityError is exceptions.IntegrityError
  assert mfjax.train.dataset.DatasetError is exceptions.DatasetError
  assert mfjax.train.run_lock.RunLockedError is exceptions.RunLockedError
  assert mfjax.control.ControllerConfigError is exceptions.ControllerConfigError
  assert ConfigError is exceptions.ConfigError and issubclass(exceptions.WorldConfigError, ConfigError)
  assert exceptions.NonFiniteError.exit_code == 3
  with pytest.raises(exceptions.WorldConfigError):
    apply_overrides(get_config("tiny"), ["world.dt=0.0"]).validate()
