"""Traffic-light phases: protected, one approach of a junction at a time.

A junction with n approaches cycles through n slots of length
T_slot = green + yellow + all_red (s); approach m is green during
[m T_slot, m T_slot + green), yellow for the next `yellow` s and red for
the rest of the cycle n T_slot. The junction's phase offset shifts the
cycle: tau = (t + t0 + offset) mod (n T_slot), where t0 is the episode's
random clock offset. Because no two approaches of a junction are ever
green together, connector lanes of one junction never cross while both
are allowed to move; the all-red interval lets the junction clear.

The state is a pure function of time, so lights need no simulator state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.configs.world import WorldConfig
from mfjax.sim.town import Town

GREEN, YELLOW, RED = 0, 1, 2


def light_state(towns: Town, k: jax.Array, clock: jax.Array, config: WorldConfig, index: jax.Array | None = None) -> jax.Array:
  """Light states (GREEN / YELLOW / RED, int32) of town k at `clock` s.

  Args:
    towns: stacked towns. k: [] town index. clock: [] s (time + clock offset).
    index: optional int32 array of light indices; -1 entries read as GREEN
      (a lane without a light). Default: all lights, [G].

  Returns:
    int32 array shaped like `index` (or [G]).
  """
  lights = towns.lights
  if index is None:
    index = jnp.arange(lights.slot.shape[1])
  safe = jnp.maximum(index, 0)
  traffic = config.traffic
  slot_len = traffic.green_s + traffic.yellow_s + traffic.all_red_s
  cycle = lights.num_slots[k, safe].astype(jnp.float32) * slot_len
  tau = jnp.mod(clock + lights.offset[k, safe], jnp.maximum(cycle, 1e-3))
  local = tau - lights.slot[k, safe].astype(jnp.float32) * slot_len
  state = jnp.where((local >= 0) & (local < traffic.green_s), GREEN,
                    jnp.where((local >= traffic.green_s) & (local < traffic.green_s + traffic.yellow_s), YELLOW, RED))
  return jnp.where((index >= 0) & lights.valid[k, safe], state, GREEN).astype(jnp.int32)


def red_window_start(slot: int, num_slots: int, offset: float, config: WorldConfig) -> float:
  """Host-side helper: a clock value (s) at which a light with this slot has just turned red.

  Used by tests and scripted scenarios to place the world in a known phase.
  """
  traffic = config.traffic
  slot_len = traffic.green_s + traffic.yellow_s + traffic.all_red_s
  start = slot * slot_len + traffic.green_s + traffic.yellow_s
  return float((start - offset) % (num_slots * slot_len))
