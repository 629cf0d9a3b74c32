"""Predicted paths as SUMO polygons, to watch them in sumo-gui (``--gui``): each vehicle's mean path over 5 s.

A shape changes nothing SUMO simulates, so a run that draws them gives the numbers of one that does not.
"""
from __future__ import annotations

from types import ModuleType

import numpy as np

from sim_bridge.network import LaneMap
from sim_bridge.online import TickPrediction

PATH_PREFIX = "lagat_path_"
PATH_COLOR = (255, 0, 255, 255)    # magenta: apart from SUMO's vehicle colours
PATH_EVERY = 5                     # predicted steps between two vertices (0.5 s)


def path_points(tick: TickPrediction, name: str, lane_map: LaneMap) -> dict[int, np.ndarray]:
    """Int vehicle id → SUMO (x, y) [V, 2] of ``name``'s mean path: its centre now, then every ``PATH_EVERY``-th
    predicted step to 5 s (canonical positions put back on each scene's carriageway, ``LaneMap.to_sumo``)."""
    ids, mean = tick.absolute(name, 50)
    cw = np.array([lane_map.carriageway_of(r).index for r in tick.recordings])[tick.scenes()]
    start = tick.batch.last_pos.numpy().astype(np.float64)[:, None]
    path = np.concatenate([start, mean[:, PATH_EVERY - 1::PATH_EVERY]], axis=1)          # [N, V, 2]
    n, v = path.shape[:2]
    xy = lane_map.to_sumo(path[..., 0].ravel(), path[..., 1].ravel(), np.repeat(cw, v)).reshape(n, v, 2)
    return {int(i): p for i, p in zip(ids, xy)}


class PathDrawer:
    """Keeps one polyline per predicted vehicle (``PATH_PREFIX`` + SUMO id) at its latest tick's path."""

    def __init__(self, sumo: ModuleType, lane_map: LaneMap, id_map: dict[str, int], name: str) -> None:
        self.sumo, self.lane_map, self.id_map, self.name = sumo, lane_map, id_map, name
        self.drawn: set[str] = set()

    def draw(self, tick: TickPrediction) -> None:
        """This tick's paths; the paths of vehicles it did not predict (gone, or without a history) removed."""
        sumo_of = {i: s for s, i in self.id_map.items()}
        now = set()
        for vid, xy in path_points(tick, self.name, self.lane_map).items():
            pid = PATH_PREFIX + sumo_of[vid]
            shape = [tuple(map(float, p)) for p in xy]
            if pid in self.drawn:
                self.sumo.polygon.setShape(pid, shape)
            else:
                self.sumo.polygon.add(pid, shape, PATH_COLOR, fill=False, layer=10, lineWidth=0.4)
            now.add(pid)
        for pid in self.drawn - now:
            self.sumo.polygon.remove(pid)
        self.drawn = now
