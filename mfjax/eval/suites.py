"""Versioned closed-loop route suites: which routes, under which weather, from which scenario keys.

A `Suite` is frozen data. Given a world (`WorldConfig`, whose seed fixes the
towns), `suite.routes(world)` resolves it to a tuple of `RouteSpec`s:

  * the `routes_per_town` longest routes (`mfjax.sim.routes` keeps each
    town's routes longest first) of each held-out evaluation town, town-major,
    optionally only the first `max_routes` of them;
  * each route at one fixed weather x daylight preset of
    `mfjax.sensors.conditions` (index = weather * 6 + daylight), spread so
    that route i has weather i % 6 and daylight (i % 6 + shift_j) % 6, with
    j = i // 6 and shift a permutation of 0..5 drawn from `seed`. Each block of 6
    routes sees every weather and every daylight once; 36 routes see all 36
    presets once;
  * the counted length min(length, `route_length_cap_m`), which the world's
    route-length hook (`DrivingEnv.reset_to(..., route_length_m=...)`) uses
    for completion, the 'completed' end and the timeout.

`suite.scenario_key(i, repeat)` is the reset key of route i in evaluation
`repeat`. It depends only on the seed, the route's place in the suite and the
repeat, never on the agent or the mask ratio, so agents and mask ratios are
compared on identical traffic. Repeats differ only in traffic and light
phases, as CARLA's repeated evaluations do.

Traffic is the world preset's own: every NPC slot of the preset is filled
(`TrafficConfig.num_vehicles`, 32 in the `cpu` world and 64 in `paper`), which
is the densest traffic the preset has. LongSet6 puts a vehicle at every spawn
point.

Suites (`SUITES`); `tag` = name@vVERSION is written into every result:

| name | routes | counted length |
|---|---|---|
| `longset6` | the 6 longest routes of each eval town (12 in the `cpu` and `paper` worlds) | capped at 100 m |
| `longset6_full` | the same routes | full (about 1.2 to 1.9 km); for accelerators |
| `smoke` | the 2 longest routes of the first eval town | capped at 40 m |

Why 100 m: in a batch that includes damaged sensors, some route usually
times out, and the batch runs until its last route ends, so the timeout sets
the wall time. `python -m experiments.bench_closed_loop` measured 43.7 ms per
route per 0.1 s decision on this 2-core CPU while it was shared with a
training run (cpu-preset model 97 % of it). The run was the 48 routes of
`longset6` x 4 mask ratios. At a cap of 100 m, a timed-out route runs
0.8 s/m * 100 m + 5 s = 85 s, i.e. 850 decisions, so the batch takes
48 * 850 * 43.7 ms = 30 min. A 120 m cap would give 35 min. An agent that
completes every route finishes in about a third of that.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import numpy as np

from mfjax.exceptions import SuiteError
from mfjax.sensors import conditions as conditions_lib
from mfjax.configs.world import WorldConfig
from mfjax.sim.town_gen import build_towns

NUM_WEATHERS = len(conditions_lib.WEATHER_NAMES)
NUM_DAYLIGHTS = len(conditions_lib.DAYLIGHT_NAMES)


@dataclasses.dataclass(frozen=True)
class RouteSpec:
  """One route of a resolved suite."""

  index: int  # place in the suite, 0-based
  town: int  # index into all towns of the world (an evaluation town)
  route: int  # route index within the town (0 = its longest)
  conditions: int  # weather * 6 + daylight, in [0, 36)
  length_m: float  # m, the counted length: min(full_length_m, cap)
  full_length_m: float  # m, the route's whole length

  @property
  def weather(self) -> str:
    return conditions_lib.WEATHER_NAMES[self.conditions // NUM_DAYLIGHTS]

  @property
  def daylight(self) -> str:
    return conditions_lib.DAYLIGHT_NAMES[self.conditions % NUM_DAYLIGHTS]


@dataclasses.dataclass(frozen=True)
class Suite:
  """A fixed, versioned set of evaluation routes (see the module docstring)."""

  name: str
  version: int
  routes_per_town: int  # the longest N routes of each evaluation town
  route_length_cap_m: Optional[float] = None  # m; None = full routes
  max_routes: Optional[int] = None  # keep only the first N routes (town-major)
  seed: int = 0  # conditions shifts and scenario keys
  description: str = ""

  @property
  def tag(self) -> str:
    """name@vVERSION, recorded in every result."""
    return f"{self.name}@v{self.version}"

  def validate(self) -> "Suite":
    if self.routes_per_town < 1:
      raise SuiteError(f"suite {self.name!r}: routes_per_town must be >= 1, got {self.routes_per_town}")
    if self.route_length_cap_m is not None and not self.route_length_cap_m > 0:
      raise SuiteError(f"suite {self.name!r}: route_length_cap_m must be > 0 m or None, got {self.route_length_cap_m}")
    if self.max_routes is not None and self.max_routes < 1:
      raise SuiteError(f"suite {self.name!r}: max_routes must be >= 1 or None, got {self.max_routes}")
    return self

  def conditions_of(self, index: int) -> int:
    """The preset index (weather * 6 + daylight) of route `index`."""
    shifts = np.random.default_rng(self.seed).permutation(NUM_DAYLIGHTS)
    weather = index % NUM_WEATHERS
    daylight = (index % NUM_WEATHERS + int(shifts[(index // NUM_WEATHERS) % NUM_DAYLIGHTS])) % NUM_DAYLIGHTS
    return weather * NUM_DAYLIGHTS + daylight

  def routes(self, world: WorldConfig) -> tuple[RouteSpec, ...]:
    """The suite's routes on `world`, town-major, each town's longest first."""
    self.validate()
    towns = build_towns(world)
    valid = np.asarray(towns.routes.valid)
    lengths = np.asarray(towns.routes.length)
    specs = []
    for town in range(world.num_train_towns, world.num_towns):
      count = int(valid[town].sum())
      if count < self.routes_per_town:
        raise SuiteError(f"suite {self.tag}: eval town {town} of world {world.name!r} has {count} routes, "
                         f"needs routes_per_town={self.routes_per_town}")
      order = np.argsort(-np.where(valid[town], lengths[town], -np.inf), kind="stable")[: self.routes_per_town]
      for route in order:
        full = float(lengths[town, route])
        length = full if self.route_length_cap_m is None else min(full, float(self.route_length_cap_m))
        specs.append((int(town), int(route), length, full))
    if self.max_routes is not None:
      specs = specs[: self.max_routes]
    return tuple(RouteSpec(index=i, town=t, route=r, conditions=self.conditions_of(i), length_m=length, full_length_m=full)
                 for i, (t, r, length, full) in enumerate(specs))

  def scenario_key(self, index: int, repeat: int = 0) -> jax.Array:
    """[2] uint32 reset key of route `index` in evaluation `repeat`."""
    key = jax.random.fold_in(jax.random.PRNGKey(self.seed), index)
    return jax.random.fold_in(key, repeat)

  def describe(self, world: WorldConfig) -> dict:
    """JSON-ready record of the suite resolved on `world`."""
    return {
        "tag": self.tag, "name": self.name, "version": self.version, "seed": self.seed,
        "routes_per_town": self.routes_per_town, "route_length_cap_m": self.route_length_cap_m,
        "max_routes": self.max_routes, "description": self.description, "world": world.name,
        "world_seed": world.seed,
        "routes": [dict(dataclasses.asdict(spec), weather=spec.weather, daylight=spec.daylight) for spec in self.routes(world)],
    }


LONGSET6 = Suite(
    name="longset6", version=1, routes_per_town=6, route_length_cap_m=100.0, seed=0,
    description="LongSet6-style: the 6 longest routes of each held-out town, dense traffic, one of 6 x 6 weather "
                "and daylight presets per route; counted length capped at 100 m for a 2-core CPU")
LONGSET6_FULL = Suite(
    name="longset6_full", version=1, routes_per_town=6, route_length_cap_m=None, seed=0,
    description="LongSet6-style at full route length (about 1.2 to 1.9 km per route), for accelerators")
SMOKE = Suite(
    name="smoke", version=1, routes_per_town=2, route_length_cap_m=40.0, max_routes=2, seed=0,
    description="2 routes of the first held-out town, capped at 40 m: a fast check of the whole loop")

SUITES: dict[str, Suite] = {s.name: s for s in (LONGSET6, LONGSET6_FULL, SMOKE)}


def get_suite(name: str) -> Suite:
  """The registered suite `name` (`SUITES`)."""
  if name not in SUITES:
    raise SuiteError(f"unknown suite {name!r}; choose one of {sorted(SUITES)}")
  return SUITES[name].validate()
