"""Shared fixtures: one tiny env (towns are built once and cached) and the compiled functions the tests share."""

import jax
import jax.numpy as jnp
import pytest

from mfjax.sim import DrivingEnv

STEPS = 120  # 6 s per scripted rollout


@pytest.fixture(scope="session")
def env():
  return DrivingEnv("tiny", split="all")


@pytest.fixture(scope="session")
def jit_reset_to(env):
  return jax.jit(env.reset_to)


@pytest.fixture(scope="session")
def run_env(env):
  """run(state, action [3], use_expert []) -> (final state, (metrics, worlds, expert waypoints)), STEPS steps.

  One compiled rollout for every scripted scenario: a constant action, or the
  expert's own action when use_expert is True.
  """

  @jax.jit
  def run(state, action, use_expert):
    def body(s, _):
      s = env.step(s, jnp.where(use_expert, s.info["expert_action"], action))
      return s, (s.metrics, s.pipeline_state, s.info["expert_waypoints"])
    return jax.lax.scan(body, state, None, length=STEPS)

  return run
