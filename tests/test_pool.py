"""Pooling closed-loop runs' conflict prediction (sim_bridge.pool) on hand-made per-pair tables; pooling real
runs is tested in test_closed_loop.py (one run pooled gives that run's own figures)."""
from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from sim_bridge.conflict_prediction import PAIR_COLUMNS, paired_from_pairs
from sim_bridge.pool import PoolError, ScoredRun, main, pool


def _run(tmp: Path, name: str, rows: list[tuple], predictors=("a", "b"), ttc: float = 1.5) -> ScoredRun:
    """A run of the given (horizon, predictor, a, b, tp, fp, fn) rows, every horizon alike."""
    table = pd.DataFrame([(h, *r) for h in ("1s", "3s", "5s") for r in rows], columns=list(PAIR_COLUMNS))
    section: dict = {"ttc_threshold_s": ttc, "drac_threshold_mps2": 3.4, "every_steps": 10, "ticks": 100,
                     "device_conflicts": 2, "partial": False}
    for p in predictors:
        section[p] = {h: {"device_conflicts_in_scope": 2, "device_conflicts_detected": 1} for h in ("1s", "3s", "5s")}
    return ScoredRun(path=tmp / name, scenario="sqm_w2", seed=len(name), partial=False, section=section,
                     pairs=table, simulation=name)


def test_pooled_counts_add_up_and_the_vehicles_of_two_runs_stay_apart(tmp_path: Path) -> None:
    rows1 = [("a", 1, 2, 3, 1, 0), ("b", 1, 2, 1, 0, 2), ("a", 2, 3, 0, 4, 0), ("b", 5, 6, 0, 1, 0)]
    rows2 = [("a", 1, 2, 0, 2, 1), ("b", 1, 2, 1, 0, 0), ("c", 1, 2, 1, 0, 0), ("c", 7, 8, 0, 1, 0)]
    r1, r2 = _run(tmp_path, "one", rows1), _run(tmp_path, "two", rows2, predictors=("a", "b", "c"))
    out = pool([r1, r2])
    assert out["dropped"] == ["c"] and list(out["paired_f1"]["horizons"]["5s"]["versus"]) == ["b"]
    a = out["a"]["5s"]
    assert (a["tp"], a["fp"], a["fn"]) == (3, 7, 1)
    assert a["f1"] == pytest.approx(2 * 3 / (2 * 3 + 7 + 1)) and a["precision"] == pytest.approx(0.3)
    assert a["device_conflicts_in_scope"] == 4 and out["device_conflicts"] == 4 and out["ticks"] == 200
    sec = out["paired_f1"]["horizons"]["3s"]
    # run one: pairs (1,2) (2,3) (5,6) over vehicles 1, 2, 3, 5, 6; run two: (1,2) over 1, 2 — its own vehicles
    assert sec["pairs"] == 4 and sec["vehicles"] == 7
    alone = paired_from_pairs(r1.pairs[r1.pairs["horizon"] == "3s"], ["a", "b"])
    assert pool([r1])["paired_f1"]["horizons"]["3s"] == alone         # one run pooled is that run


def test_runs_that_cannot_be_pooled_are_refused_with_the_folder_named(tmp_path: Path) -> None:
    rows = [("a", 1, 2, 1, 0, 0), ("b", 1, 2, 0, 0, 1)]
    one = _run(tmp_path, "one", rows)
    with pytest.raises(PoolError, match=r"two: conflict_prediction.ttc_threshold_s = 2.0"):
        pool([one, _run(tmp_path, "two", rows, ttc=2.0)])
    with pytest.raises(PoolError, match="reference predictor 'a'"):
        pool([one, _run(tmp_path, "two", [("b", 1, 2, 0, 0, 1)], predictors=("b",))])
    with pytest.raises(PoolError, match="the same simulation"):
        pool([one, _run(tmp_path, "one", rows)])


def test_cli_names_a_folder_that_is_not_a_run(tmp_path: Path, capsys) -> None:
    assert main([str(tmp_path)]) == 2
    assert f"{tmp_path}: not a run folder" in capsys.readouterr().err
