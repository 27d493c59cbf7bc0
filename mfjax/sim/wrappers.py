"""Wrappers: auto-reset with a fresh scenario, and the standard training stack.

brax's `AutoResetWrapper` restores the episode's first state, which would
replay one scenario (town, route, traffic) forever. `FreshAutoResetWrapper`
instead draws a new scenario from `reset(rng)` whenever an episode ends:
each env carries its own scenario key in `info["scenario_rng"]`, split at
every reset, so the sequence of scenarios is deterministic per env.

The fresh reset is computed under `lax.cond(any(done))` when the wrapped env
is batched (this wrapper outermost, as in `create_env`), so steps where no
episode ends pay nothing for it. When the wrapper itself is vmapped, cond
becomes a select and both branches run (correct, slower).

Only the environment's own parts of the state are replaced on reset
(pipeline_state, obs and the `INFO_KEYS` of `info`); wrapper bookkeeping
(`steps`, `truncation`, `episode_metrics`, ...) follows brax's conventions,
and `metrics` / `reward` / `done` keep describing the step that ended.
"""

from __future__ import annotations

import brax.envs
import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from mfjax.configs.world import WorldConfig
from mfjax.sim.env import INFO_KEYS, DrivingEnv


def _split(key: jax.Array) -> tuple[jax.Array, jax.Array]:
  if key.ndim == 1:
    a, b = jax.random.split(key)
    return a, b
  pairs = jax.vmap(jax.random.split)(key)  # [B, 2, 2]
  return pairs[:, 0], pairs[:, 1]


class FreshAutoResetWrapper(Wrapper):
  """Resets finished episodes to a newly drawn scenario (see module docstring).

  Args:
    env: the env to wrap; batched envs (a VmapWrapper inside) take keys [B, 2].
    batch_size: when set, `reset` takes one key and splits it into this many
      (the VmapWrapper inside must then have batch_size=None).
  """

  def __init__(self, env: brax.envs.Env, batch_size: int | None = None):
    super().__init__(env)
    self.batch_size = batch_size

  def reset(self, rng: jax.Array) -> State:
    if self.batch_size is not None:
      rng = jax.random.split(rng, self.batch_size)
    return self.env.reset(rng)

  def step(self, state: State, action: jax.Array) -> State:
    if "steps" in state.info:
      state.info["steps"] = jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"])
    state = state.replace(done=jnp.zeros_like(state.done))
    state = self.env.step(state, action)

    def with_fresh(state: State) -> State:
      rng_reset, rng_keep = _split(state.info["scenario_rng"])
      fresh = self.env.reset(rng_reset)
      done = state.done

      def where_done(new, old):
        mask = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim)) > 0
        return jnp.where(mask, new, old)

      info = dict(state.info)
      for key in INFO_KEYS:
        info[key] = jax.tree.map(where_done, fresh.info[key], state.info[key])
      info["scenario_rng"] = where_done(fresh.info["scenario_rng"], rng_keep)
      return state.replace(pipeline_state=jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state),
                           obs=jax.tree.map(where_done, fresh.obs, state.obs), info=info)

    return jax.lax.cond(jnp.any(state.done > 0), with_fresh, lambda s: s, state)


def create_env(config: WorldConfig | str = "tiny", batch_size: int | None = None, episode_length: int | None = None,
               action_repeat: int = 1, split: str = "train", **env_kwargs) -> brax.envs.Env:
  """DrivingEnv -> EpisodeWrapper (optional) -> VmapWrapper (optional) -> FreshAutoResetWrapper.

  With `batch_size`, reset takes one key and splits it into the batch; with
  `batch_size=None`, reset takes keys [B, 2]. `batch_size=0` applies no
  VmapWrapper (one unbatched env).
  """
  env: brax.envs.Env = DrivingEnv(config, split=split, **env_kwargs)
  if episode_length is not None:
    env = EpisodeWrapper(env, episode_length, action_repeat)
  if batch_size != 0:
    env = VmapWrapper(env, None)
  return FreshAutoResetWrapper(env, batch_size or None)
