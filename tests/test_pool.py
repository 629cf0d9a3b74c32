"""Pooling closed-loop runs' conflict prediction (sim_bridge.pool) on hand-made per-pair tables; pooling real
runs is tested in test_closed_loop.py (one run pooled gives that run's own figures)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd
import pytest

import numpy as np

from fixtures_data import NO_SPACE, full_disk_at
from lagat.bootstrap import ClusterTotals, paired_bootstrap
from sim_bridge.conflict_prediction import LEAD_COLUMNS, PAIR_COLUMNS, paired_from_pairs
from sim_bridge.pool import HORIZONS, PoolError, ScoredRun, load_run, main, pool, pooled_markdown
from sim_bridge.scoring import VEHICLE_COLUMNS


def _run(tmp: Path, name: str, rows: list[tuple], predictors=("a", "b"), ttc: float = 1.5,
         vehicles: pd.DataFrame | None = None, leads: dict[str, list[float]] | None = None,
         ssm_pairs: tuple[pd.DataFrame, pd.DataFrame] | None = None) -> ScoredRun:
    """A run of the given (predictor, a, b, tp, fp, fn) pair rows, every horizon alike, per-vehicle error
    sums (default: one vehicle, the same error for every predictor) and lead times of the detected device
    conflicts per predictor (default: one, 2 s ahead)."""
    leads = {p: (leads or {}).get(p, [2.0]) for p in predictors}
    lead_table = pd.DataFrame([(h, p, 1, 2, 10.0 + k, lead) for h in HORIZONS for p, ls in leads.items()
                               for k, lead in enumerate(ls)], columns=list(LEAD_COLUMNS))
    table = pd.DataFrame([(h, *r) for h in HORIZONS for r in rows], columns=list(PAIR_COLUMNS))
    section: dict = {"ttc_threshold_s": ttc, "drac_threshold_mps2": 3.4, "every_steps": 10, "ticks": 100,
                     "device_conflicts": 2, "partial": False}
    for p in predictors:
        section[p] = {h: {"device_conflicts_in_scope": 2, "device_conflicts_detected": len(leads[p])}
                      for h in HORIZONS}
    if vehicles is None:
        vehicles = _vehicles({p: {1: (4, 2.0)} for p in predictors})
    return ScoredRun(path=tmp / name, scenario="sqm_w2", seed=len(name), partial=False, section=section,
                     pairs=table, leads=lead_table, vehicles=vehicles, ssm_pairs=ssm_pairs, simulation=name)


def _vehicles(per_predictor: dict[str, dict[int, tuple[int, float]]]) -> pd.DataFrame:
    """prediction_vehicles rows: predictor → {vehicle: (samples, error sum)}, every horizon and metric alike."""
    return pd.DataFrame([(p, h, m, v, n, e) for p, per in per_predictor.items() for h in HORIZONS
                         for m in ("ade", "fde") for v, (n, e) in per.items()], columns=list(VEHICLE_COLUMNS))


def test_pooled_counts_add_up_and_the_vehicles_of_two_runs_stay_apart(tmp_path: Path) -> None:
    rows1 = [("a", 1, 2, 3, 1, 0), ("b", 1, 2, 1, 0, 2), ("a", 2, 3, 0, 4, 0), ("b", 5, 6, 0, 1, 0)]
    rows2 = [("a", 1, 2, 0, 2, 1), ("b", 1, 2, 1, 0, 0), ("c", 1, 2, 1, 0, 0), ("c", 7, 8, 0, 1, 0)]
    r1, r2 = _run(tmp_path, "one", rows1), _run(tmp_path, "two", rows2, predictors=("a", "b", "c"))
    out = pool([r1, r2])["conflict_prediction"]
    assert out["dropped"] == ["c"] and list(out["paired_f1"]["horizons"]["5s"]["versus"]) == ["b"]
    a = out["a"]["5s"]
    assert (a["tp"], a["fp"], a["fn"]) == (3, 7, 1)
    assert a["f1"] == pytest.approx(2 * 3 / (2 * 3 + 7 + 1)) and a["precision"] == pytest.approx(0.3)
    assert a["device_conflicts_in_scope"] == 4 and out["device_conflicts"] == 4 and out["ticks"] == 200
    b = out["paired_f1"]["horizons"]["3s"]["versus"]["b"]
    # run one: pairs (1,2) (2,3) (5,6) over vehicles 1, 2, 3, 5, 6; run two: (1,2) over 1, 2 — its own vehicles
    assert b["pairs"] == 4 and b["vehicles"] == 7
    alone = paired_from_pairs(r1.pairs[r1.pairs["horizon"] == "3s"], ["a", "b"])
    assert pool([r1])["conflict_prediction"]["paired_f1"]["horizons"]["3s"] == alone   # one run pooled is that run
    flipped = pool([r1], reference="b")["conflict_prediction"]["paired_f1"]["horizons"]["3s"]["versus"]["a"]
    assert flipped["diff"] == pytest.approx(-alone["versus"]["b"]["diff"]) and flipped["pairs"] == 3


def test_the_pooled_median_lead_is_over_the_detections_of_all_runs(tmp_path: Path) -> None:
    rows = [("a", 1, 2, 1, 0, 0), ("b", 1, 2, 0, 0, 1)]
    one = _run(tmp_path, "one", rows, leads={"a": [1.0, 4.0, 5.0], "b": []})
    two = _run(tmp_path, "two", rows, leads={"a": [0.5], "b": [3.0]})
    out = pool([one, two])["conflict_prediction"]
    assert out["a"]["3s"]["median_lead_s"] == 2.5 and out["a"]["3s"]["device_conflicts_detected"] == 4
    assert out["b"]["3s"]["median_lead_s"] == 3.0
    assert pool([one])["conflict_prediction"]["b"]["5s"]["median_lead_s"] is None      # nothing detected
    assert "| 2.5/2.5/2.5 |" in pooled_markdown(pool([one, two]))
    # paired: run one has no b detection, run two's conflict at t = 10 s both detected (0.5 − 3.0 s)
    lead = pool([one, two])["conflict_prediction"]["paired_lead"]["horizons"]["5s"]["versus"]["b"]
    assert (lead["conflicts"], lead["only_reference"], lead["only_other"]) == (1, 3, 0)
    assert lead["diff_s"] == pytest.approx(-2.5) and lead["diff_ci"] == pytest.approx([-2.5, -2.5])
    three = _run(tmp_path, "three", rows, leads={"a": [1.0, 4.0], "b": [2.0, 1.0, 0.5]})
    lead = pool([three])["conflict_prediction"]["paired_lead"]["horizons"]["1s"]["versus"]["b"]
    assert (lead["conflicts"], lead["only_other"], lead["diff_s"]) == (2, 1, pytest.approx(1.0))   # (−1 + 3) / 2
    assert lead["p_earlier"] == 1.0
    one.section["a"]["1s"]["device_conflicts_detected"] = 2               # a lead file that is not the run's
    with pytest.raises(PoolError, match=r"one/conflict_leads.parquet: 3 detections of a at 1s, but metrics.json "
                                        r"counts 2"):
        pool([one, two])


def test_ssm_agreement_pools_the_pair_tables_of_every_run_and_needs_them_all(tmp_path: Path) -> None:
    def pairs(rows):      # (a, b, min_ttc, cls), as the device's also classed by its encounter type
        return pd.DataFrame(rows, columns=["a", "b", "min_ttc", "cls"]).assign(type_cls="following")
    one = _run(tmp_path, "one", [], ssm_pairs=(pairs([(1, 2, 1.0, "car_following"), (3, 4, 0.5, "lateral_merge")]),
                                               pairs([(1, 2, 1.2, "car_following")])))
    two = _run(tmp_path, "two", [], ssm_pairs=(pairs([(1, 2, 0.8, "car_following")]),
                                               pairs([(1, 2, 0.7, "car_following"), (5, 6, 1.0, "lateral_merge")])))
    ag = pool([one, two])["ssm_agreement"]
    assert (ag["pairs_ours"], ag["pairs_device"], ag["pairs_both"]) == (3, 3, 2)     # (1, 2) of each run: two pairs
    cf = ag["car_following"]
    assert cf["jaccard"] == 1.0 and cf["min_ttc_pairs_compared"] == 2
    assert cf["min_ttc_diff_median_abs_s"] == pytest.approx(0.15)                    # |1.0 − 1.2|, |0.8 − 0.7|
    assert ag["lateral_merge"]["pairs_ours"] == 1 and ag["lateral_merge"]["pairs_device"] == 1
    without = pool([one, _run(tmp_path, "three", [])])
    assert without["ssm_agreement"] is None and "SSM agreement not pooled" in pooled_markdown(without)


def test_pooled_errors_are_sample_weighted_and_each_run_keeps_its_vehicles(tmp_path: Path) -> None:
    one = _vehicles({"a": {1: (10, 5.0), 2: (10, 7.0)}, "b": {1: (10, 6.0), 2: (10, 9.0)}})
    two = _vehicles({"a": {1: (30, 9.0)}, "b": {1: (30, 12.0)}, "c": {1: (30, 1.0)}})
    out = pool([_run(tmp_path, "one", [], vehicles=one), _run(tmp_path, "two", [], vehicles=two)])
    assert out["prediction_dropped"] == ["c"] and set(out["prediction"]) == {"a", "b"}
    assert out["prediction"]["a"]["5s"] == {"n": 50, "ade": pytest.approx(21 / 50), "fde": pytest.approx(21 / 50)}
    paired = out["prediction_paired"]["3s"]["ade"]
    assert paired["clusters"] == 3 and paired["n"] == 50                 # vehicle 1 of each run: two vehicles
    assert paired["versus"]["b"]["diff"] == pytest.approx((21 - 27) / 50)
    # resampled within each run: run two's one vehicle is in every resample, once, so the difference varies
    # only with run one's two vehicles (diffs −1 and −2 over 10 samples each, plus run two's −3 over 30):
    # always 50 samples, the difference between (−1 −1 −3) / 50 and (−2 −2 −3) / 50
    assert paired["strata"] == 2
    lo, hi = paired["versus"]["b"]["diff_ci"]
    assert lo == pytest.approx(-7 / 50) and hi == pytest.approx(-5 / 50)
    assert "drawn within each of the 2 runs" in pooled_markdown(out)


def test_cluster_totals_rebuilt_from_their_table_resample_alike() -> None:
    rng = np.random.default_rng(0)
    keys = rng.integers(0, 40, 500)
    totals = {n: ClusterTotals() for n in ("a", "b")}
    for t in totals.values():
        t.add(keys, rng.random(500))
    rebuilt = {n: ClusterTotals.from_table(*t.table()) for n, t in totals.items()}
    assert paired_bootstrap(rebuilt, "a") == paired_bootstrap(totals, "a")
    with pytest.raises(ValueError, match="repeat"):
        ClusterTotals.from_table(np.array([1, 1]), np.ones(2), np.ones(2))


def test_runs_that_cannot_be_pooled_are_refused_with_the_folder_named(tmp_path: Path) -> None:
    rows = [("a", 1, 2, 1, 0, 0), ("b", 1, 2, 0, 0, 1)]
    one = _run(tmp_path, "one", rows)
    with pytest.raises(PoolError, match=r"two: conflict_prediction.ttc_threshold_s = 2.0"):
        pool([one, _run(tmp_path, "two", rows, ttc=2.0)])
    old = _run(tmp_path, "old", rows)
    old.section["time_of_device_conflict"] = "dated at the instant of its min TTC"   # a run of before the 19th session
    with pytest.raises(PoolError, match=r"old: conflict_prediction.time_of_device_conflict = 'dated at the instant"):
        pool([one, old])
    with pytest.raises(PoolError, match="reference predictor 'a'"):
        pool([one, _run(tmp_path, "two", [("b", 1, 2, 0, 0, 1)], predictors=("b",))])
    with pytest.raises(PoolError, match="the same traffic"):
        pool([one, _run(tmp_path, "one", rows)])
    # one name, two models: their figures would be blended
    one = dataclasses.replace(one, checkpoints={"a": "aaaa", "b": None})
    two = dataclasses.replace(_run(tmp_path, "two", rows), checkpoints={"a": "bbbb", "b": None})
    with pytest.raises(PoolError, match=r"predictor 'a' is checkpoint aaaa in .*one but bbbb in .*two"):
        pool([one, two])
    assert pool([one, dataclasses.replace(two, checkpoints={"a": "aaaa", "b": None})])["conflict_prediction"]


def test_a_run_without_vehicles_is_refused_for_what_it_lacks(tmp_path: Path, capsys) -> None:
    from sim_bridge.run import main as run_main
    out = tmp_path / "empty"
    assert run_main(["--scenario", "sqm_w2", "--demand-scale", "0", "--duration", "5", "--warmup", "5",
                     "--predictors", "cv", "--pipeline", "off", "--no-plots", "--no-progress", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main([str(out)]) == 2
    assert "no vehicle was inserted, so the SSM device logged nothing" in capsys.readouterr().err


def test_a_run_without_a_scored_tick_is_refused_for_what_it_lacks(tmp_path: Path, capsys) -> None:
    """3 s from the first step: no tick has a full history and its future, so prediction_vehicles.parquet is
    empty; the pool said "the reference predictor 'cv' is not in RUN", though cv was one of its predictors."""
    from sim_bridge.run import main as run_main
    out = tmp_path / "short"
    assert run_main(["--scenario", "sqm_w2", "--duration", "3", "--warmup", "0", "--predictors", "cv,ca",
                     "--pipeline", "off", "--no-plots", "--no-progress", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main([str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out}: no prediction was scored (prediction_vehicles.parquet holds no sample): 0 prediction tick(s)" in err
    assert "no sample at 1s, 3s, 5s" in err and "reference predictor" not in err


def test_cli_names_a_folder_that_is_not_a_run(tmp_path: Path, capsys) -> None:
    assert main([str(tmp_path)]) == 2
    assert f"{tmp_path}: not a run folder" in capsys.readouterr().err


def test_the_pooled_summary_gives_the_runs_tick_spacing(tmp_path: Path) -> None:
    """``every_steps`` is a block length: runs with ``--predict-every`` 10 and ``--conflict-every`` 5 score ticks 10
    steps apart (their ``spacing_steps``), and the pooled summary says so, as each run's does."""
    rows = [("a", 1, 2, 1, 0, 0), ("b", 1, 2, 0, 0, 1)]
    one, two = _run(tmp_path, "one", rows), _run(tmp_path, "two", rows)
    one.section["spacing_steps"], two.section["spacing_steps"] = [10, 10], [9, 12]
    cp = pool([one, two])["conflict_prediction"]
    assert cp["spacing_steps"] == [9, 12]
    assert "(the first tick of every 10 steps, 9–12 steps apart)" in pooled_markdown(pool([one, two]))
    del two.section["spacing_steps"]                     # a run made before the spacing was recorded
    assert "(every 10 steps)" in pooled_markdown(pool([one, two]))


def test_the_pooled_figures_do_not_depend_on_the_order_the_runs_are_given_in(tmp_path: Path) -> None:
    """The run's place in the list was its stratum, part of every vehicle's key, and the keys order the bootstrap's
    draws: ``pool B A`` gave other intervals (and P) than ``pool A B`` of the same runs (on three real sqm_w2 runs
    29 of 274 values of pooled.json moved). Now the strata follow scenario and seed; only the runs' listing and the
    default reference (the first run's first predictor) follow the order given."""
    rng = np.random.default_rng(3)

    def run(name: str, n_vehicles: int) -> ScoredRun:
        errors = {p: {v: (10, float(rng.uniform(1, 5))) for v in range(1, n_vehicles + 1)} for p in ("a", "b")}
        rows = [(p, v, v + 1, *map(int, rng.integers(0, 3, 3))) for p in ("a", "b") for v in range(1, n_vehicles)]
        return _run(tmp_path, name, rows, vehicles=_vehicles(errors))

    runs = [run("one", 6), run("three", 9), run("seven", 5)]
    given, turned = pool(runs, reference="a"), pool(runs[::-1], reference="a")
    assert given.pop("runs") == turned.pop("runs")[::-1]
    assert given == turned


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory) -> dict[str, Path]:
    """Short real sqm_w2 runs (cv, ca; seeds 1 and 2) to pool, seed 3 with cv alone over a longer duration, and seed
    1 again with a longer warm-up (its measured window overlaps s1's)."""
    from sim_bridge.run import main as run_main
    root = tmp_path_factory.mktemp("runs")
    runs = {"s1": ("1", "cv,ca", "12", "20"), "s2": ("2", "cv,ca", "12", "20"), "s3": ("3", "cv", "16", "20"),
            "s1_warmup25": ("1", "cv,ca", "10", "25")}
    for name, (seed, predictors, duration, warmup) in runs.items():
        assert run_main(["--scenario", "sqm_w2", "--duration", duration, "--warmup", warmup, "--seed", seed,
                         "--predictors", predictors, "--pipeline", "off", "--no-plots", "--no-progress",
                         "--out", str(root / name)]) == 0
    return {name: root / name for name in runs}


def test_pooled_json_is_written_last_and_an_earlier_pool_removed_first(real_runs, tmp_path, monkeypatch,
                                                                        capsys) -> None:
    """pooled.json marks a whole pool (as results.json an evaluation): it was written first, so a later file that
    could not be written (the disk full by then, simulated as in test_full_disk) left the new pooled.json beside
    the earlier pool's provenance.json and figures; and a pool with --no-plots into an earlier pool's --out kept
    that pool's figures beside its new pooled.json."""
    out = tmp_path / "pooled"
    assert main([str(real_runs["s1"]), "--out", str(out)]) == 0
    assert (out / "prediction_by_horizon.png").is_file()
    with monkeypatch.context() as mp:
        full_disk_at(mp, "provenance.json")
        capsys.readouterr()
        assert main([str(real_runs["s1"]), str(real_runs["s2"]), "--out", str(out)]) == 1
    assert not (out / "pooled.json").exists() and not list(out.glob("*.png")) and not list(out.glob(".*.tmp"))
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"error: {out / 'provenance.json'}: cannot write ({NO_SPACE}); {out} holds no pooled.json: "
        f"its other files are incomplete")
    assert main([str(real_runs["s1"]), str(real_runs["s2"]), "--out", str(out), "--no-plots"]) == 0
    assert len(json.loads((out / "pooled.json").read_text())["runs"]) == 2 and not list(out.glob("*.png"))


def test_a_run_of_the_same_seed_with_another_warm_up_is_the_same_traffic(real_runs) -> None:
    """The warm-up only moves the measured window over one seed's traffic: s1 (20 + 12 s) and s1_warmup25 (25 + 10 s)
    share 7 s of the same vehicles at the same places, which the pool counted twice as vehicles of two runs."""
    one, other = (pd.read_parquet(real_runs[n] / "trajectories.parquet") for n in ("s1", "s1_warmup25"))
    shared = one.merge(other, on=["t", "vehicle_id"], suffixes=("", "_other"))
    assert len(shared) > 100 and (shared["x"] == shared["x_other"]).all() and (shared["y"] == shared["y_other"]).all()
    with pytest.raises(PoolError, match=r"s1 and .*s1_warmup25: the same traffic"):
        pool([load_run(real_runs["s1"]), load_run(real_runs["s1_warmup25"])])


def test_a_sweep_folder_notes_the_run_it_does_not_pool_and_an_empty_pattern_says_so(real_runs, tmp_path,
                                                                                     capsys) -> None:
    """A sweep's run that failed leaves its folder with only its log (no metrics.json): the pool of the sweep's
    folder dropped it without a word; and a shell pattern that matched nothing was 'not a run folder … holds none'."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    for name in ("s1", "s2"):                                 # a sweep folder's runs (symlinked here)
        (sweep / f"sqm_w2__{name}").symlink_to(real_runs[name], target_is_directory=True)
    (sweep / "sqm_w2__s9").mkdir()
    (sweep / "sqm_w2__s9" / "sweep_stdout.log").write_text("error: SUMO failed\n")   # as sweep.execute leaves it
    (sweep / "pooled").mkdir()                                # not a run's: no note
    assert main([str(sweep)]) == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [f"note: {sweep / 'sqm_w2__s9'}: not pooled, no metrics.json (a run that did "
                                         f"not finish: failed or killed)"]
    assert "# 2 closed-loop runs pooled" in captured.out
    assert main([str(tmp_path / "seed*")]) == 2
    assert capsys.readouterr().err == (f"error: {tmp_path / 'seed*'}: no such folder (a shell pattern that matched "
                                       f"nothing)\n")


def test_a_run_of_an_older_version_pools_and_a_metrics_json_without_its_counts_is_named(real_runs, tmp_path,
                                                                                       capsys) -> None:
    """A run made before the encounter count, the tick spacing and the teleport count were written pools, those
    figures None; a metrics.json without a count every run writes (a damaged file) was a KeyError traceback."""
    import shutil
    old = tmp_path / "old"
    shutil.copytree(real_runs["s2"], old)
    metrics = json.loads((old / "metrics.json").read_text())
    for key in ("device_encounters", "spacing_steps"):
        del metrics["conflict_prediction"][key]
    del metrics["ssm_agreement"]["tracks_broken_at_teleports"]
    (old / "metrics.json").write_text(json.dumps(metrics))
    pooled = pool([load_run(real_runs["s1"]), load_run(old)])
    assert pooled["conflict_prediction"]["device_encounters"] is None
    assert pooled["conflict_prediction"]["spacing_steps"] is None
    assert pooled["ssm_agreement"]["tracks_broken_at_teleports"] is None
    del metrics["conflict_prediction"]["ticks"], metrics["conflict_prediction"]["cv"]["5s"]["device_conflicts_in_scope"]
    (old / "metrics.json").write_text(json.dumps(metrics))
    assert main([str(real_runs["s1"]), str(old)]) == 2
    assert capsys.readouterr().err == (f"error: {old / 'metrics.json'}: conflict_prediction lacks ticks, "
                                       f"cv.5s.device_conflicts_in_scope (a damaged file: every run writes them)\n")


def test_pooled_figures_of_real_runs_are_their_sample_weighted_sums(real_runs) -> None:
    """Against each run's own metrics.json: pooled ADE / FDE is Σ n·mean / Σ n over runs of other sample counts (not
    the mean of the runs' means), P / R / F1 are of the summed (tick, pair) counts, the counts add up."""
    names = ("s1", "s2", "s3")
    metrics = [json.loads((real_runs[n] / "metrics.json").read_text()) for n in names]
    pooled = pool([load_run(real_runs[n]) for n in names])
    assert pooled["prediction_dropped"] == ["ca"] and pooled["conflict_prediction"]["dropped"] == ["ca"]
    for h in HORIZONS:
        runs = [m["prediction"]["cv"][h] for m in metrics]
        n = [r["n"] for r in runs]
        assert len(set(n)) == len(n) and pooled["prediction"]["cv"][h]["n"] == sum(n)
        for m in ("ade", "fde"):
            weighted = sum(r["n"] * r[m] for r in runs) / sum(n)
            assert pooled["prediction"]["cv"][h][m] == pytest.approx(weighted, rel=1e-6)
            assert abs(weighted - sum(r[m] for r in runs) / len(runs)) > 1e-3       # the check tells them apart
        cp = pooled["conflict_prediction"]["cv"][h]
        tp, fp, fn = (sum(m["conflict_prediction"]["cv"][h][k] for m in metrics) for k in ("tp", "fp", "fn"))
        assert (cp["tp"], cp["fp"], cp["fn"]) == (tp, fp, fn) and cp["f1"] == (2 * tp / (2 * tp + fp + fn)
                                                                               if tp + fp + fn else None)
    for key in ("ticks", "device_conflicts"):
        assert pooled["conflict_prediction"][key] == sum(m["conflict_prediction"][key] for m in metrics)
