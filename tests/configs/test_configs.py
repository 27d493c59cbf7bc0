import dataclasses

import jax
import jax.numpy as jnp
import pytest

from mfjax.configs import PRESETS, VARIANTS, Config, ConfigError, apply_overrides, get_config


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_validate_and_are_hashable(name):
  config = get_config(name)
  assert config.name == name
  assert hash(config) == hash(get_config(name))
  with pytest.raises(dataclasses.FrozenInstanceError):
    config.name = "other"  # type: ignore[misc]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_validates(variant):
  for preset in ("tiny", "cpu", "cpu_lowres"):
    get_config(preset, variant)


def test_paper_preset_has_the_papers_numbers():
  c = get_config("paper")
  assert (c.camera.height, c.camera.width) == (160, 704)
  assert (c.lidar.bev_size, c.lidar.pixels_per_meter) == (256, 8.0)
  assert c.model.stage_widths == (72, 216) and c.model.feature_dim == 512
  assert c.model.mbt_depth_bins == (25, 13) and c.model.mbt_polar_columns == (176, 176)
  assert (c.model.vit_layers, c.model.vit_heads, c.model.token_dim) == (4, 4, 512)
  assert c.model.decoder_layers == 4 and c.model.waypoint_hidden == 256
  assert (c.optimizer.learning_rate, c.optimizer.weight_decay) == (1e-4, 0.01)
  assert c.loss.detection_heatmap == 0.2 and c.loss.waypoints == 1.0
  # 95 % of the max depth is the paper's ~30.5 m MBT reach.
  assert abs(c.model.max_depth * c.model.mbt_depth_fractions[1][1] - 30.4) < 0.2


def test_the_shipped_models_are_the_cpu_lowres_cpu_and_cpu_2026a_presets():
  """The embedded model is `cpu_lowres`'s; the two before it (assets/cpu_imitation, cpu_2026a_imitation) are
  `cpu`'s and `cpu_2026a`'s."""
  import json
  import os

  from mfjax.checkpoints import EMBEDDED_MODEL
  from mfjax.configs import config_from_dict

  assets = os.path.dirname(EMBEDDED_MODEL)
  path, cpu_path = os.path.join(EMBEDDED_MODEL, "config.json"), os.path.join(assets, "cpu_imitation", "config.json")
  earlier = os.path.join(assets, "cpu_2026a_imitation", "config.json")
  if not all(os.path.exists(p) for p in (path, cpu_path, earlier)):
    pytest.skip("no embedded models in this checkout")
  assert os.path.basename(EMBEDDED_MODEL) == "cpu_lowres_imitation"
  embedded = config_from_dict(json.load(open(path)))
  low = get_config("cpu_lowres")
  assert embedded.name == "cpu_lowres" and embedded.rollout.dagger_beta == 0.5
  assert (embedded.train.augment_mask_ratio, embedded.train.augment_ratio_draw) == (0.75, "uniform")
  assert (embedded.camera, embedded.lidar, embedded.model) == (low.camera, low.lidar, low.model)
  cpu_model = config_from_dict(json.load(open(cpu_path)))
  assert cpu_model.model == get_config("cpu").model and cpu_model.train.augment_mask_ratio == 0.5
  assert (cpu_model.camera, cpu_model.lidar) == (get_config("cpu").camera, get_config("cpu").lidar)
  shipped, preset = config_from_dict(json.load(open(earlier))), get_config("cpu_2026a")
  # The 4-stage TransFuser fields got cpu-sized values after the export; MaskFuser does not read them.
  transfuser_only = {"deep_stage_widths", "deep_stage_depths", "gpt_image_anchors", "gpt_bev_anchors",
                     "deep_mbt_depth_bins", "join_widths"}
  model = {f.name for f in dataclasses.fields(shipped.model)} - transfuser_only
  assert {k: getattr(shipped.model, k) for k in model} == {k: getattr(preset.model, k) for k in model}
  for section in ("camera", "lidar", "loss", "optimizer", "train", "rollout"):
    assert getattr(shipped, section) == getattr(preset, section), section
  fast = get_config("cpu")
  assert fast.model != preset.model
  assert (fast.camera, fast.lidar) == (preset.camera, preset.lidar)  # the same sensors, so the same pictures


def test_cpu_lowres_is_cpu_at_half_the_sensor_resolution_with_the_same_token_grid():
  """Half the camera pixels and BEV cells, the same view (fields of view, 32 m of BEV) and the same tokens."""
  low, cpu = get_config("cpu_lowres"), get_config("cpu")
  assert (low.camera.height, low.camera.width) == (cpu.camera.height // 2, cpu.camera.width // 2)
  assert low.camera.focal_px == cpu.camera.focal_px / 2 and low.camera.camera_fov_deg == cpu.camera.camera_fov_deg
  assert low.lidar.bev_size == cpu.lidar.bev_size // 2 and low.lidar.range_m == cpu.lidar.range_m == 32.0
  # A token (and a patch that masking or patch damage blanks) covers the same view in both.
  assert low.model.token_px == cpu.model.token_px // 2
  for preset in (low, cpu):
    grid = (preset.camera.height // preset.model.token_px, preset.camera.width // preset.model.token_px,
            preset.lidar.bev_size // preset.model.token_px)
    assert grid == (2, 8, 4)
  changed = {f.name for f in dataclasses.fields(low.model) if getattr(low.model, f.name) != getattr(cpu.model, f.name)}
  assert changed == {"mbt_polar_columns", "patch_size", "gpt_image_anchors", "gpt_bev_anchors"}
  assert low.model.mbt_polar_columns == (low.camera.width // 4, low.camera.width // 8)  # one per image column
  for section in ("loss", "optimizer", "train", "rollout", "world", "controller"):
    assert getattr(low, section) == getattr(cpu, section), section


def test_config_is_a_valid_jit_static_argument():
  calls = []

  def f(x, config: Config):
    calls.append(1)
    return x * config.model.token_dim

  jitted = jax.jit(f, static_argnums=1)
  assert jitted(jnp.ones(()), get_config("tiny")) == 32
  jitted(jnp.ones(()), get_config("tiny"))  # an equal config must hit the cache
  assert len(calls) == 1


def test_overrides_parse_and_coerce():
  c = apply_overrides(get_config("tiny"), ["model.vit_layers=3", "loss.bev=1", "model.early_fusion=plain", "model.mbt_depth_bins=[4, 2]"])
  assert c.model.vit_layers == 3
  assert c.loss.bev == 1.0 and isinstance(c.loss.bev, float)
  assert c.model.early_fusion == "plain"
  assert c.model.mbt_depth_bins == (4, 2)
  assert apply_overrides(c, ["--loss.norm_pix_loss=True"]).loss.norm_pix_loss is True


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.vit_layer=3", "no field 'vit_layer'"),
        ("model.vit_layers=2.5", "expected a int"),
        ("model=3", "is a section"),
        ("model.mbt_depth_bins=(1, 2, 3)", "expected 2 values"),
        ("novalue", "must look like"),
        ("loss.norm_pix_loss=1", "True or False"),
    ],
)
def test_bad_overrides_name_the_problem(override, message):
  with pytest.raises(ConfigError, match=message):
    apply_overrides(get_config("tiny"), [override])


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.early_fusion='mbtt'", "early_fusion"),
        ("model.vit_heads=3", "not divisible"),
        ("camera.height=100", "divisible"),
        ("model.mbt_fusion_grid=(3, 0)", "mbt_fusion_grid"),
        ("loss.bev=-1.0", "loss.bev"),
    ],
)
def test_bad_field_values_are_rejected(override, message):
  with pytest.raises(ConfigError, match=message):
    get_config("tiny", overrides=[override])


def test_unknown_names_are_rejected():
  with pytest.raises(ConfigError, match="unknown config"):
    get_config("huge")
  with pytest.raises(ConfigError, match="unknown variant"):
    get_config("tiny", "swin")


@pytest.mark.parametrize("name", ["paper", "cpu", "cpu_lowres", "cpu_2026a", "tiny"])
@pytest.mark.parametrize("variant", ["maskfuser", "transfuser", "image_only"])
def test_config_round_trips_through_json(name, variant):
  import dataclasses
  import json

  from mfjax.configs import config_from_dict

  config = get_config(name, variant)
  assert config_from_dict(json.loads(json.dumps(dataclasses.asdict(config)))) == config


def test_config_from_dict_names_unknown_fields():
  from mfjax.configs import ConfigError, config_from_dict

  with pytest.raises(ConfigError, match="rollout.num_env"):
    config_from_dict({"rollout": {"num_env": 3}})
  with pytest.raises(ConfigError, match="rollout.num_envs must be > 0"):
    config_from_dict({"rollout": {"num_envs": 0}})
