"""The top-down renderer and the rollout GIF."""

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from mfjax.sim import render


def test_render_state_and_gif(env, jit_reset_to, run_env, tmp_path):
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(0), jnp.int32(0))
  _, (_, worlds, waypoints) = run_env(state, jnp.zeros(3, jnp.float32), jnp.asarray(True))
  frames = render.unstack(worlds, stride=40)  # 3 states
  fig = render.render_state(env.towns, frames[-1], env.config, waypoints=np.asarray(waypoints[80]))
  pixels = render.figure_to_array(fig)
  plt.close(fig)
  assert pixels.ndim == 3 and pixels.shape[2] == 3 and pixels.std() > 10

  # A view updated in place from another state draws exactly what a fresh view of the new state draws.
  fig, ax = plt.subplots(figsize=(6, 6))
  view = render.TopDownView(ax, env.towns, env.config)
  view.update(frames[0], np.asarray(waypoints[0]) + 3.0)
  first = render.figure_to_array(fig)
  view.update(frames[-1], np.asarray(waypoints[80]))
  np.testing.assert_array_equal(render.figure_to_array(fig), pixels)
  assert np.any(first != pixels)  # the two states do look different
  plt.close(fig)

  path = tmp_path / "rollout.gif"
  render.save_gif(str(path), env.towns, frames, env.config, view_m=30.0)
  assert path.stat().st_size > 1000
