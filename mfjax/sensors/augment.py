"""TransFuser 2022's LiDAR rotation augmentation: the LiDAR view and its labels turned about the LiDAR mount.

    angle = draw_rotation(key, max_deg=20.0, prob=0.9)                 # [] rad, 0 when not applied
    points = rotate_points(points, angle)                              # [P, 4] LiDAR frame
    scene = rotate_scene(scene, angle, centre=lidar.position[:2])      # ego-frame primitives + ego pose
    xy = rotate_about(xy, angle, centre=lidar.position[:2])            # waypoints, target point

The rule (autonomousvision/transfuser, branch 2022, `team_code_transfuser/data.py`
with `config.py`'s `augment`, `inv_augment_prob` 0.1, `aug_max_rotation` 20):
with probability 1 - inv_augment_prob a frame is augmented by an angle drawn
uniformly in +-aug_max_rotation degrees; the LiDAR points, the BEV map, the
boxes (centres and yaws), the ego waypoints and the target point are all
turned by that one rotation, about the LiDAR. In mfjax the angle is positive
counter-clockwise (vehicle frame, x forward, y left, seen from above), and a
rotated frame is exactly what a LiDAR yawed by -angle at the same mount would
see: `rotate_scene` moves the ego's world pose accordingly, so labels rendered
from the rotated scene (ground map, vehicle boxes) are the rotated view.

Departure: TransFuser also shifts the camera crop by angle / 60 deg x 320 px;
mfjax renders only the cropped view, so the camera (and its depth and
semantic labels) stays unchanged, as the MaskFuser issue asks. The LiDAR
revolves 360 deg, so rotating its points loses nothing that the histogram's
field (32 m ahead) could show.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.sensors.scene import Scene


def draw_rotation(rng: jax.Array, max_deg: float, prob: float) -> jax.Array:
  """[] float32 rad: with probability `prob` an angle uniform in [-max_deg, max_deg] deg, else 0."""
  key_apply, key_angle = jax.random.split(rng)
  angle = jnp.deg2rad(jax.random.uniform(key_angle, (), jnp.float32, -max_deg, max_deg))
  return jnp.where(jax.random.uniform(key_apply, ()) < prob, angle, 0.0).astype(jnp.float32)


def _rotation(angle: jax.Array) -> jax.Array:
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])  # [2, 2], counter-clockwise


def rotate_about(xy: jax.Array, angle: jax.Array, centre=(0.0, 0.0)) -> jax.Array:
  """Points [..., 2] (m) turned by `angle` (rad, counter-clockwise) about `centre` [2] (same frame)."""
  centre = jnp.asarray(centre, jnp.float32)[:2].reshape((1,) * (jnp.ndim(xy) - 1) + (2,))
  return (xy - centre) @ _rotation(angle).T + centre


def rotate_points(points: jax.Array, angle: jax.Array) -> jax.Array:
  """LiDAR points [P, 4] (x, y, z m in the LiDAR frame, intensity) turned about the sensor's vertical axis.

  z and intensity are unchanged; padding points at the origin stay there.
  """
  return jnp.concatenate([rotate_about(points[..., :2], angle), points[..., 2:]], axis=-1)


def rotate_scene(scene: Scene, angle: jax.Array, centre) -> Scene:
  """The scene turned by `angle` about the ego-frame point `centre` (the LiDAR mount, [2] m).

  Every primitive's centre turns about `centre` and its yaw grows by `angle`;
  the ego's world pose becomes that of a vehicle yawed by -angle about the
  same mount, so `ground_classes` of a rotated ego-frame point reads the
  ground under the original point (the rotated scene is a consistent view).
  """
  centre = jnp.asarray(centre, jnp.float32)[:2]
  turn = lambda xy: rotate_about(xy, angle, centre)  # noqa: E731
  vehicles = scene.vehicles.replace(center=turn(scene.vehicles.center), yaw=scene.vehicles.yaw + angle)
  obstacles = scene.obstacles.replace(center=turn(scene.obstacles.center), yaw=scene.obstacles.yaw + angle)
  cylinders = scene.cylinders.replace(center=turn(scene.cylinders.center))
  lights = scene.lights.replace(position=turn(scene.lights.position), yaw=scene.lights.yaw + angle)
  # World pose of the virtual ego: yaw - angle, and the mount's world position unchanged:
  # p + R(yaw) c = p' + R(yaw') c.
  yaw = scene.ego_yaw - angle
  mount = lambda y: _rotation(y) @ centre  # noqa: E731
  position = scene.ego_position + mount(scene.ego_yaw) - mount(yaw)
  return scene.replace(vehicles=vehicles, obstacles=obstacles, cylinders=cylinders, lights=lights,
                       ego_position=position, ego_yaw=yaw)
