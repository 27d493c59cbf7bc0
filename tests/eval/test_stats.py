"""Bootstrap intervals over routes: exact cases, a plain-numpy reference, coverage, pairing, per-route tables."""

import json

import numpy as np
import pytest

from experiments import results_ci
from mfjax.eval.stats import mean_ci, paired_difference_ci, per_route


def test_a_constant_has_a_zero_width_interval_and_bad_input_is_named():
  ci = mean_ci([3.5] * 12)
  assert (ci.mean, ci.low, ci.high, ci.n) == (3.5, 3.5, 3.5, 12)
  with pytest.raises(ValueError, match="at least 2"):
    mean_ci([1.0])
  with pytest.raises(ValueError, match="finite"):
    mean_ci([1.0, np.nan])
  with pytest.raises(ValueError, match="same routes"):
    paired_difference_ci([1.0, 2.0], [1.0, 2.0, 3.0])


def test_the_interval_is_the_percentile_of_resampled_means():
  """Against a plain loop: the same resamples (numpy's generator, seed 0), quantiles of their means."""
  x = np.array([10.0, 55.0, 60.0, 62.0, 70.0, 88.0, 100.0, 35.0])
  rng = np.random.default_rng(0)
  rows = rng.integers(0, len(x), size=(2000, len(x)))
  means = sorted(float(np.mean([x[i] for i in row])) for row in rows)
  low, high = np.quantile(means, [0.025, 0.975])
  ci = mean_ci(x, resamples=2000, seed=0)
  assert ci.mean == pytest.approx(x.mean()) and ci.low == pytest.approx(low) and ci.high == pytest.approx(high)
  assert ci.low < ci.mean < ci.high


def test_95_percent_intervals_of_12_routes_cover_the_true_mean_about_95_percent_of_the_time():
  """400 simulated suites of 12 normal per-route scores. The percentile bootstrap is known to under-cover for
  small n (about 0.91 expected at n = 12); the band [0.86, 0.98] was set from that before the first run."""
  rng = np.random.default_rng(1)
  covered = []
  for k in range(400):
    ci = mean_ci(rng.normal(60.0, 20.0, 12), resamples=2000, seed=k)
    covered.append(ci.low <= 60.0 <= ci.high)
  assert 0.86 <= np.mean(covered) <= 0.98, np.mean(covered)


def test_pairing_removes_the_spread_routes_share():
  """b = a + 2 on every route plus a little noise: the paired interval is tight around 2, the unpaired one is not."""
  rng = np.random.default_rng(2)
  a = rng.uniform(0.0, 100.0, 12)
  b = a + 2.0 + rng.normal(0.0, 0.5, 12)
  paired = paired_difference_ci(a, b)
  assert paired.low < 2.0 < paired.high and paired.high - paired.low < 1.5
  assert mean_ci(b).high - mean_ci(b).low > 20.0


def _rows():
  rows = []
  for ratio, offset in ((0.0, 0.0), (0.5, -10.0)):
    for route in range(3):
      for repeat in range(2):
        rows.append({"mask_ratio": ratio, "index": route, "repeat": repeat, "ds": 50.0 + 10 * route + repeat + offset,
                     "rc": 100.0})
  return rows


def test_per_route_means_over_repeats_and_the_markdown_table(capsys, tmp_path):
  table = per_route(_rows())
  np.testing.assert_allclose(table[0.0], [50.5, 60.5, 70.5])
  np.testing.assert_allclose(table[0.5], [40.5, 50.5, 60.5])
  with pytest.raises(ValueError, match="different numbers of repeats"):
    per_route(_rows()[:-1])
  path = tmp_path / "results.json"
  path.write_text(json.dumps({"model-x": {"repeats": 2, "routes": _rows()}}))
  results_ci.main([str(path)])
  out = capsys.readouterr().out
  assert "| model-x | 0.5 | 3 x 2 | 50.50 [" in out and "-10.00 [-10.00, -10.00]" in out


def test_two_models_are_compared_paired_over_their_shared_routes(capsys, tmp_path):
  """--versus: B = A - 10 at ratio 0.5 on every route (the rows above): the paired difference is exactly -10."""
  a = {"suite": {"tag": "s@v1", "seed": 0}, "world": "tiny", "repeats": 2,
       "routes": [r for r in _rows() if r["mask_ratio"] == 0.0]}
  b = dict(a, routes=[dict(r, mask_ratio=0.0) for r in _rows() if r["mask_ratio"] == 0.5])
  old, new = tmp_path / "old.json", tmp_path / "new.json"
  old.write_text(json.dumps({"model-a": a}))
  new.write_text(json.dumps({"model-b": b}))
  results_ci.main([str(new), "--agent", "model-b", "--versus", f"{old}:model-a"])
  out = capsys.readouterr().out
  assert "| 0 | 3 x 2 | 60.50 [" in out and "| 50.50 [" in out and "-10.00 [-10.00, -10.00]" in out
  new.write_text(json.dumps({"model-b": dict(b, suite={"tag": "s@v1", "seed": 1})}))
  with pytest.raises(SystemExit):
    results_ci.main([str(new), "--agent", "model-b", "--versus", f"{old}:model-a"])
  assert "suite seed 1 vs 0" in capsys.readouterr().err


def test_the_two_level_interval_with_one_seed_is_the_route_paired_interval():
  from mfjax.eval.stats import seeds_routes_difference_ci, seeds_routes_mean_ci

  rng = np.random.default_rng(3)
  a = rng.normal(60, 20, size=(1, 12))
  b = a + rng.normal(4, 6, size=(1, 12))
  for two, one in ((seeds_routes_difference_ci(a, b, resamples=3000), paired_difference_ci(a[0], b[0], resamples=3000)),
                   (seeds_routes_mean_ci(b, resamples=3000), mean_ci(b[0], resamples=3000))):
    assert (two.mean, two.low, two.high) == pytest.approx((one.mean, one.low, one.high), rel=1e-12)
    assert (two.n, two.level) == (one.n, one.level)
  constant = seeds_routes_difference_ci(np.full((2, 5), 3.0), np.full((3, 5), 7.5))
  assert (constant.mean, constant.low, constant.high) == (4.5, 4.5, 4.5)
  with pytest.raises(ValueError, match="same routes"):
    seeds_routes_difference_ci(np.zeros((2, 5)), np.zeros((2, 6)))
  with pytest.raises(ValueError, match="seeds >= 1, routes >= 2"):
    seeds_routes_mean_ci(np.zeros(5))


def test_the_two_level_interval_against_a_plain_loop():
  """The same draws (routes first, then each row's seeds) by a plain Python loop over resamples, each row's seed
  offsets from its seed mean scaled by sqrt(k / (k - 1)) first."""
  from mfjax.eval.stats import seeds_routes_difference_ci

  rng = np.random.default_rng(4)
  a0, b0 = rng.normal(50, 10, size=(3, 6)), rng.normal(55, 10, size=(2, 6))
  a = a0.mean(0) + (a0 - a0.mean(0)) * np.sqrt(3 / 2)
  b = b0.mean(0) + (b0 - b0.mean(0)) * np.sqrt(2 / 1)
  gen = np.random.default_rng(0)
  routes = gen.integers(0, 6, size=(500, 6))
  sa, sb = gen.integers(0, 3, size=(500, 3)), gen.integers(0, 2, size=(500, 2))
  diffs = [np.mean([b[s][routes[k]].mean() for s in sb[k]]) - np.mean([a[s][routes[k]].mean() for s in sa[k]])
           for k in range(500)]
  low, high = np.quantile(diffs, [0.025, 0.975])
  ci = seeds_routes_difference_ci(a0, b0, resamples=500)
  assert ci.mean == pytest.approx(b0.mean() - a0.mean())
  assert (ci.low, ci.high) == (pytest.approx(low), pytest.approx(high))


def test_the_two_level_interval_covers_seed_noise_that_the_route_interval_misses():
  """Two rows with the same true score, 3 training seeds each whose offsets (std 8) dwarf the traffic noise
  (std 2) around routes shared by both. Over 300 simulated studies the two-level 95 % interval of the
  difference covers 0 at least 85 % of the time, and the route-only interval of the seed means (which ignores
  the seeds) at most 70 %; both bounds were set before the first run from the design (3 seeds under-cover).
  Measured: 0.853 for the plain two-level percentile interval, 0.913 with the sqrt(k / (k - 1)) seed
  correction it now applies, 0.087 route-only."""
  from mfjax.eval.stats import seeds_routes_difference_ci

  rng = np.random.default_rng(5)
  two_level, route_only = [], []
  for _ in range(300):
    routes = rng.normal(60, 15, size=12)
    a = routes + rng.normal(0, 8, size=(3, 1)) + rng.normal(0, 2, size=(3, 12))
    b = routes + rng.normal(0, 8, size=(3, 1)) + rng.normal(0, 2, size=(3, 12))
    ci = seeds_routes_difference_ci(a, b, resamples=1000)
    two_level.append(ci.low <= 0 <= ci.high)
    flat = paired_difference_ci(a.mean(0), b.mean(0), resamples=1000)
    route_only.append(flat.low <= 0 <= flat.high)
  assert np.mean(two_level) >= 0.85 and np.mean(route_only) <= 0.70
