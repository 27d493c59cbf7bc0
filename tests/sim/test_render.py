"""The top-down renderer and the rollout GIF."""

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim import render


def test_render_state_and_gif(env, jit_reset_to, run_env, tmp_path):
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(0), jnp.int32(0))
  _, (_, worlds, waypoints) = run_env(state, jnp.zeros(3, jnp.float32), jnp.asarray(True))
  frames = render.unstack(worlds, stride=40)  # 3 states
  fig = render.render_state(env.towns, frames[-1], env.config, waypoints=np.asarray(waypoints[80]))
  pixels = render.figure_to_array(fig)
  assert pixels.ndim == 3 and pixels.shape[2] == 3 and pixels.std() > 10
  path = tmp_path / "rollout.gif"
  render.save_gif(str(path), env.towns, frames, env.config, view_m=30.0)
  assert path.stat().st_size > 1000
