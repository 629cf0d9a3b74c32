"""A run's metrics checked against its scenario's calibration targets (``[targets]`` of the scenario file).

One function decides whether a run meets what its scenario is calibrated for, so that summary.md, the sweep
table (``scenarios/sweeps/calibration.toml`` runs both sites over eight seeds) and the slow calibration
tests all apply the same definition.
"""
from __future__ import annotations

from dataclasses import dataclass

from sim_bridge.scenario import CalibrationTargets


@dataclass(frozen=True)
class TargetCheck:
    name: str
    value: float | None     # None: the run has no such figure (e.g. the SSM device was off)
    target: float
    at_least: bool          # True: value >= target is met; False: value <= target is met

    @property
    def met(self) -> bool | None:
        if self.value is None:
            return None
        return self.value >= self.target if self.at_least else self.value <= self.target

    def text(self) -> str:
        mark = {True: "met", False: "NOT met", None: "not measured"}[self.met]
        value = "n/a" if self.value is None else f"{self.value:.3g}"
        return f"{self.name} {value} ({'≥' if self.at_least else '≤'} {self.target:g}): {mark}"


def check_targets(metrics: dict, targets: CalibrationTargets) -> list[TargetCheck]:
    """The checks of every target the scenario sets (empty if it sets none)."""
    sim, ssm = metrics.get("sim", {}), metrics.get("sumo_ssm", {})
    checks = []
    if targets.min_speed_share is not None:
        lim, ms = sim.get("speed_limit_mps"), sim.get("mean_speed_mps")
        share = ms / lim if ms is not None and lim else None
        checks.append(TargetCheck("mean speed / limit", share, targets.min_speed_share, True))
    if targets.max_last_to_first_third is not None:
        thirds = sim.get("mean_speed_by_third_mps") or [None, None, None]
        first, last = thirds[0], thirds[-1]
        ratio = last / first if first and last is not None else None
        # strictly below in the wording; a ratio exactly at the target is vanishingly rare
        checks.append(TargetCheck("last / first third mean speed", ratio, targets.max_last_to_first_third, False))
    if targets.min_ttc_conflicts is not None:
        n = ssm.get("ttc_below_threshold")
        checks.append(TargetCheck("device TTC conflicts (rows)", None if n is None else float(n),
                                  float(targets.min_ttc_conflicts), True))
    if targets.max_incident_share is not None:
        ins = sim.get("vehicles_inserted")
        incidents = (sim.get("collisions") or 0) + (sim.get("teleports") or 0)
        checks.append(TargetCheck("(collisions + teleports) / inserted", incidents / ins if ins else None,
                                  targets.max_incident_share, False))
    return checks


def all_met(checks: list[TargetCheck]) -> bool:
    return all(c.met for c in checks)


def summary_lines(metrics: dict, targets: CalibrationTargets) -> list[str]:
    """summary.md section: one line per target (none if the scenario sets no targets)."""
    checks = check_targets(metrics, targets)
    if not checks:
        return []
    head = "all met" if all_met(checks) else "NOT all met"
    note = " (partial run: figures cover only the steps done)" if metrics.get("partial") else ""
    return (["", f"Calibration targets of the scenario file (set for its full duration): {head}{note}", ""]
            + [f"- {c.text()}" for c in checks])
