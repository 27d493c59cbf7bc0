"""The route-length cap: completion, the 'completed' end and the timeout use min(cap, length); no cap changes nothing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.sim import infractions

FULL_BRAKE = jnp.array([0.0, 0.0, 1.0], jnp.float32)


@pytest.fixture(scope="module")
def reset_capped(env):
  return jax.jit(lambda rng, cap: env.reset_to(rng, jnp.int32(0), jnp.int32(0), cap))


def test_uncapped_reset_counts_the_full_route(env, jit_reset_to, reset_capped, run_env):
  full = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(0), jnp.int32(0))
  assert float(full.pipeline_state.route_length) == pytest.approx(float(env.towns.routes.length[0, 0]))
  huge = reset_capped(jax.random.PRNGKey(0), jnp.float32(1e6))  # a cap longer than the route changes nothing
  a, (metrics_a, _, _) = run_env(full, FULL_BRAKE, jnp.asarray(True))
  b, (metrics_b, _, _) = run_env(huge, FULL_BRAKE, jnp.asarray(True))
  for key in metrics_a:
    np.testing.assert_array_equal(np.asarray(metrics_a[key]), np.asarray(metrics_b[key]), err_msg=key)
  np.testing.assert_array_equal(np.asarray(a.pipeline_state.ego.position), np.asarray(b.pipeline_state.ego.position))


def test_capped_route_completes_at_the_cap(env, reset_capped, run_env):
  cap = 15.0
  state = reset_capped(jax.random.PRNGKey(0), jnp.float32(cap))
  assert float(state.pipeline_state.route_length) == cap
  final, (metrics, _, _) = run_env(state, FULL_BRAKE, jnp.asarray(True))  # the expert drives 6 s
  world = final.pipeline_state
  assert int(world.infractions.status) == infractions.COMPLETED
  assert float(world.progress.completion) == 100.0
  assert float(world.progress.progress_m) <= cap
  assert float(np.sum(metrics["completed"])) == 1.0
  # The same drive on the full route is still running, at a completion of progress / full length.
  full = reset_capped(jax.random.PRNGKey(0), jnp.float32(1e6))
  final_full, _ = run_env(full, FULL_BRAKE, jnp.asarray(True))
  assert int(final_full.pipeline_state.infractions.status) == infractions.RUNNING
  assert float(final_full.pipeline_state.progress.completion) < 100.0 * 40.0 / float(env.towns.routes.length[0, 0])


def test_capped_route_times_out_on_its_own_length(reset_capped, run_env, env):
  cap = 1.0  # timeout = 0.8 s/m * 1 m + 5 s = 5.8 s, inside the 6 s rollout
  state = reset_capped(jax.random.PRNGKey(0), jnp.float32(cap))
  final, _ = run_env(state, FULL_BRAKE, jnp.asarray(False))
  inf = final.pipeline_state.infractions
  expected = env.config.infractions.timeout_s_per_m * cap + env.config.infractions.timeout_base_s
  assert int(inf.status) == infractions.TIMED_OUT
  assert expected < float(inf.end_time) <= expected + env.config.dt + 1e-4
