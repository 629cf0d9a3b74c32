"""The ``StepObserver`` protocol: how later issues plug into the ONE run loop of ``sim_bridge.run``.

An observer gets the run's metadata once (``on_start``), every measured step's canonical frame
(``on_step``), and returns metric sections to merge into metrics.json at the end (``on_end``); it may write
its own files into ``meta.out_dir``. ``on_end`` is also called on an interrupted run (``meta.partial`` tells
it), so observers leave partial output too. Observers must not keep references to frame arrays they
mutate: frames are shared by all observers of a step.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from sim_bridge.network import LaneMap
from sim_bridge.scenario import ScenarioConfig


@dataclass
class RunMeta:
    scenario: str
    seed: int
    out_dir: Path
    config: ScenarioConfig
    lane_map: LaneMap
    dt: float
    warmup_s: float
    n_steps: int                       # measured steps planned
    location: str
    id_map: dict[str, int] = field(default_factory=dict)   # SUMO id -> int id, grows during the run
    partial: bool = False              # set before on_end when the run stopped early


@runtime_checkable
class StepObserver(Protocol):
    def on_start(self, meta: RunMeta) -> None: ...

    def on_step(self, frame: dict[str, np.ndarray], step: int) -> None: ...

    def on_end(self) -> dict: ...
