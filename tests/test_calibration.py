"""Calibration targets: parsed from the scenario file, checked by one function on a run's metrics."""
from __future__ import annotations

from pathlib import Path

import pytest

from sim_bridge.calibration import all_met, check_targets, summary_lines
from sim_bridge.scenario import CalibrationTargets, ScenarioError, load_scenario


def _metrics(speed: float = 18.0, thirds=(18.0, 12.0, 8.0), ttc: int | None = 12, collisions: int = 2,
             inserted: int = 800) -> dict:
    return {"partial": False,
            "sim": {"mean_speed_mps": speed, "speed_limit_mps": 22.22, "mean_speed_by_third_mps": list(thirds),
                    "collisions": collisions, "teleports": 0, "vehicles_inserted": inserted},
            "sumo_ssm": {"ttc_below_threshold": ttc}}


W2 = CalibrationTargets(min_speed_share=0.7, min_ttc_conflicts=10, max_incident_share=0.01)
W1 = CalibrationTargets(max_last_to_first_third=0.5, min_ttc_conflicts=10, max_incident_share=0.01)


def test_each_target_decides_on_its_own_figure() -> None:
    assert all_met(check_targets(_metrics(), W2)) and all_met(check_targets(_metrics(), W1))
    cases = [(_metrics(speed=15.5), W2, "mean speed / limit"),            # 69.8 % of the limit
             (_metrics(ttc=9), W2, "device TTC conflicts (rows)"),
             (_metrics(collisions=9), W2, "(collisions + teleports) / inserted"),   # 1.1 %
             (_metrics(thirds=(15.1, 10.5, 7.8)), W1, "last / first third mean speed")]   # 0.517
    for metrics, targets, failing in cases:
        checks = check_targets(metrics, targets)
        assert [c.name for c in checks if not c.met] == [failing]
    # boundary: exactly 10 conflicts and exactly 1 % incidents are met
    assert all_met(check_targets(_metrics(ttc=10, collisions=8), W2))


def test_device_off_is_not_measured_and_not_met() -> None:
    checks = check_targets(_metrics(ttc=None), W2)
    ttc = next(c for c in checks if c.name.startswith("device"))
    assert ttc.met is None and not all_met(checks) and "not measured" in ttc.text()


def test_no_targets_no_checks_no_summary() -> None:
    assert check_targets(_metrics(), CalibrationTargets()) == []
    assert summary_lines(_metrics(), CalibrationTargets()) == []
    lines = summary_lines({**_metrics(speed=10.0), "partial": True}, W2)
    assert "NOT all met" in lines[1] and "partial run" in lines[1]


def test_site_scenarios_declare_the_issue_targets() -> None:
    assert load_scenario("sqm_w2").targets == W2 and load_scenario("sqm_w1").targets == W1


@pytest.mark.parametrize("text, key", [("[targets]\nmin_speed = 0.7\n", "targets.min_speed"),
                                       ("[targets]\nmin_ttc_conflicts = 2.5\n", "targets.min_ttc_conflicts"),
                                       ("[targets]\nmax_incident_share = -1\n", "targets.max_incident_share")])
def test_bad_target_names_file_and_key(tmp_path: Path, text: str, key: str) -> None:
    src = (Path(__file__).parent.parent / "scenarios" / "us101.toml").read_text()
    p = tmp_path / "bad.toml"
    p.write_text(src + "\n" + text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(str(p))
    assert "bad.toml" in str(err.value) and repr(key) in str(err.value)
