"""Paired cluster bootstrap: exact on known shifts, invariant to duplicating a vehicle's samples, seeded."""
import numpy as np
import pytest
import torch

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.bootstrap import ClusterTotals, cluster_keys, key_groups, resampled_means
from lagat.bootstrap import paired_bootstrap as paired_totals
from lagat.evaluate import evaluate_predictors, markdown_table
from lagat.synthetic import synthetic_scenes


def paired_bootstrap(errors: dict, clusters, reference: str, **kw) -> dict:
    """Per-sample errors → per-cluster totals (added in two parts, as batches arrive) → the bootstrap."""
    return paired_totals({name: _totals(clusters, e) for name, e in errors.items()}, reference, **kw)


def _totals(clusters, errors) -> ClusterTotals:
    t, half = ClusterTotals(), len(errors) // 2
    t.add(clusters[:half], errors[:half])
    t.add(clusters[half:], errors[half:])
    return t


def test_known_shift_gives_exact_difference_and_ratio():
    rng = np.random.default_rng(0)
    a = rng.gamma(2.0, 1.0, 500)
    res = paired_bootstrap({"a": a, "b": a + 0.25, "c": 2 * a}, np.arange(500), "a", n_boot=300)
    b, c = res["versus"]["b"], res["versus"]["c"]
    assert b["diff"] == pytest.approx(-0.25) and b["diff_ci"] == pytest.approx([-0.25, -0.25])
    assert b["p_lower"] == 1.0
    assert c["ratio"] == pytest.approx(0.5) and c["ratio_ci"] == pytest.approx([0.5, 0.5])
    assert res["n"] == 500 and res["clusters"] == 500


def test_interval_matches_normal_theory_for_independent_samples():
    rng = np.random.default_rng(1)
    n = 4000
    a, b = rng.normal(1.0, 1.0, n), rng.normal(1.1, 1.0, n)
    res = paired_bootstrap({"a": a, "b": b}, np.arange(n), "a", n_boot=2000, seed=3)["versus"]["b"]
    half = 1.96 * np.std(a - b, ddof=1) / np.sqrt(n)
    lo, hi = res["diff_ci"]
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.1)
    assert lo < res["diff"] < hi


def test_duplicated_samples_within_a_vehicle_do_not_narrow_the_interval():
    rng = np.random.default_rng(2)
    a, b = rng.normal(1.0, 1.0, 300), rng.normal(1.2, 1.0, 300)
    once = paired_bootstrap({"a": a, "b": b}, np.arange(300), "a", seed=5)["versus"]["b"]
    rep = lambda x: np.repeat(x, 8)  # noqa: E731  (each vehicle seen in 8 scenes)
    clustered = paired_bootstrap({"a": rep(a), "b": rep(b)}, rep(np.arange(300)), "a", seed=5)["versus"]["b"]
    iid = paired_bootstrap({"a": rep(a), "b": rep(b)}, np.arange(2400), "a", seed=5)["versus"]["b"]
    assert clustered["diff_ci"] == pytest.approx(once["diff_ci"])
    width = lambda r: r["diff_ci"][1] - r["diff_ci"][0]  # noqa: E731
    assert width(iid) < 0.5 * width(clustered)                 # what ignoring the clusters would claim


def test_seeded_and_checked():
    x = np.random.default_rng(4).random(50)
    keys = cluster_keys(np.zeros(50), np.arange(50) % 7)
    one = paired_bootstrap({"a": x, "b": x[::-1]}, keys, "a", seed=9)
    assert one == paired_bootstrap({"a": x, "b": x[::-1]}, keys, "a", seed=9) and one["clusters"] == 7
    assert cluster_keys([1], [5])[0] != cluster_keys([0], [5])[0]
    with pytest.raises(ValueError, match="reference"):
        paired_bootstrap({"a": x}, keys, "z")
    short = ClusterTotals()
    short.add(keys[:-1], x[:-1])
    with pytest.raises(ValueError, match="same samples"):
        paired_totals({"a": _totals(keys, x), "b": short}, "a")
    with pytest.raises(ValueError, match="49 errors for 50"):
        short.add(keys, x[:-1])


def test_evaluation_reports_paired_intervals_on_its_samples():
    scenes = synthetic_scenes(4, seed=3, accel_std=0.4, n=10)
    for s in scenes:                      # the same ten vehicles in every scene of a recording
        s.vehicle_id = torch.arange(1, 11)
    res = evaluate_predictors([ConstantAcceleration(), ConstantVelocity()], scenes, batch_size=3, progress=False,
                              groups=[0, 0, 1, 1])
    p = res["paired"]["5s"]["ade"]
    assert p["reference"] == "ca" and p["n"] == res["predictors"]["cv"]["metrics"]["5s"]["n"]
    assert p["clusters"] == 20            # 10 vehicle ids in each of two recordings
    assert p["versus"]["cv"]["diff"] == pytest.approx(res["predictors"]["ca"]["metrics"]["5s"]["ade"]
                                                     - res["predictors"]["cv"]["metrics"]["5s"]["ade"])
    assert "Paired differences" in markdown_table({"s": res})
    with pytest.raises(ValueError, match="scene groups"):
        evaluate_predictors([ConstantVelocity()], scenes, progress=False, groups=[0])


def test_resampled_ratios_take_a_denominator_per_column():
    rng = np.random.default_rng(2)
    sums, counts = rng.uniform(0, 5, (40, 2)), rng.integers(1, 9, 40).astype(float)
    shared = resampled_means(sums, counts, n_boot=300, seed=4)
    per_column = resampled_means(sums, np.stack([counts, 2 * counts], axis=1), n_boot=300, seed=4)
    assert np.allclose(per_column[:, 0], shared[:, 0]) and np.allclose(per_column[:, 1], shared[:, 1] / 2)
    zero = resampled_means(sums, np.zeros((40, 2)), n_boot=10)
    assert not np.isfinite(zero).any()                   # an empty denominator is flagged, not an error
    with pytest.raises(ValueError, match="vehicle pairs for 40 rows"):
        resampled_means(sums, counts, n_boot=10, ends=np.zeros((39, 2)))


def test_strata_keep_each_groups_cluster_count():
    # 10 clusters of error 1 in one run, 30 of error 0 in another: drawn within each run, every resample
    # keeps 10 of the first, so its mean is 0.25 exactly; drawn together, the first run's share varies
    sums, counts = np.r_[np.ones(10), np.zeros(30)][:, None], np.ones(40)
    strata = key_groups(cluster_keys(np.r_[np.zeros(10), np.ones(30)], np.arange(40)))
    assert np.allclose(resampled_means(sums, counts, n_boot=300, strata=strata), 0.25)
    assert resampled_means(sums, counts, n_boot=300).std() > 0.03
    # one stratum draws what no strata draws
    assert np.array_equal(resampled_means(sums, counts, n_boot=300, seed=2, strata=np.zeros(40)),
                          resampled_means(sums, counts, n_boot=300, seed=2))
    pairs = np.array([[1, 2], [2, 3]])
    with pytest.raises(ValueError, match="more than one stratum"):
        resampled_means(np.ones((2, 1)), np.ones(2), n_boot=10, ends=pairs, strata=np.array([0, 1]))
    with pytest.raises(ValueError, match="3 strata for 2 rows"):
        resampled_means(np.ones((2, 1)), np.ones(2), n_boot=10, strata=np.zeros(3))


def test_a_predictor_without_error_has_no_ratio_and_the_table_is_written(recwarn):
    """Stopped vehicles (or a constant-speed recording): constant velocity's error is exactly 0, so the ratio
    to it has no finite resample; its interval was None and ``paired_markdown`` failed on it with a TypeError
    (``lagat.evaluate`` then wrote no results.json), after two divide-by-zero RuntimeWarnings on stderr."""
    from lagat.bootstrap import paired_markdown
    clusters = np.repeat(np.arange(4), 5)
    res = paired_bootstrap({"lagat": np.full(20, 0.3), "cv": np.zeros(20)}, clusters, "lagat", n_boot=100)
    v = res["versus"]["cv"]
    assert v["diff"] == pytest.approx(0.3) and v["ratio_ci"] is None and not np.isfinite(v["ratio"])
    lines = paired_markdown({"5s": {"ade": res, "fde": res}})
    assert lines[-1] == "| 5s | cv | 4 | +0.300 [+0.300, +0.300] | — | +0.300 [+0.300, +0.300] | 0.000 |"
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
