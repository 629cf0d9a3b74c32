"""Top-down ``rgb_array`` frames of the merge zone (matplotlib Agg, no display needed).

Lanes are the network's recorded lanes as canonical boxes (``sim_bridge.rollout.LaneGeometry``: x range,
centre y, width), drawn in the canonical frame (x along travel to the right, y from the left road edge
downwards). Vehicles are their canonical boxes; the ego is red, forecast centres at 1/3/5 s are dots.
"""
from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from sim_bridge.network import LaneMap
from sim_bridge.rollout import LaneGeometry

MERGE_COLOUR, MAIN_COLOUR = "#c9c2a6", "#9a9a9a"


class TopDownRenderer:
    """One figure reused for every frame; ``draw`` returns ``uint8 [H, W, 3]``."""

    def __init__(self, lane_map: LaneMap, size: tuple[int, int], view_m: float, dpi: int = 100) -> None:
        self.geom = LaneGeometry(lane_map)
        # same lanes, same order as LaneGeometry's rows
        self.is_merge = np.array([info.is_merge for lid, info in lane_map.lanes.items()
                                  if not lid.startswith(":") and info.record], dtype=bool)
        self.size = size
        self.view_m = view_m
        self.fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0, 0, 1, 1))

    def draw(self, frame: dict[str, np.ndarray], ego_id: int, forecasts: dict[int, np.ndarray],
             cw: int = 0) -> np.ndarray:
        """The view around the ego on carriageway ``cw`` (vehicles of the ego's carriageway only)."""
        ax = self.ax
        ax.clear()
        ax.set_axis_off()
        ego = np.flatnonzero(frame["vehicle_id"] == ego_id)
        on = self.geom.cw == cw
        x_mid = float(self.geom.x1[on].max()) / 2 if on.any() else 0.0
        shown = np.ones(len(frame["vehicle_id"]), dtype=bool)
        if len(ego):
            e = int(ego[0])
            x_mid = float(frame["x"][e]) + self.view_m / 6   # ego at one third of the view
            shown = frame["recording"] == frame["recording"][e]
        for x0, x1, yc, w, merge in zip(self.geom.x0[on], self.geom.x1[on], self.geom.yc[on], self.geom.w[on],
                                        self.is_merge[on]):
            colour = MERGE_COLOUR if merge else MAIN_COLOUR
            ax.add_patch(Rectangle((x0, yc - w / 2), x1 - x0, w, facecolor=colour, edgecolor="white", lw=0.8))
        for r in np.flatnonzero(shown):
            vid = int(frame["vehicle_id"][r])
            L, W = float(frame["length"][r]), float(frame["width"][r])
            colour = "#d62728" if vid == ego_id else "#1f5fa8"
            ax.add_patch(Rectangle((frame["x"][r] - L / 2, frame["y"][r] - W / 2), L, W, facecolor=colour))
            fc = forecasts.get(vid)
            if fc is not None and vid != ego_id:
                ax.plot(fc[:, 0], fc[:, 1], ".", color="#ff9f1c", ms=3)
        y_hi = float((self.geom.yc[on] + self.geom.w[on] / 2).max()) if on.any() else 20.0
        half_h = max(y_hi, self.view_m * self.size[1] / self.size[0]) / 2 + 1.0
        ax.set_xlim(x_mid - self.view_m / 2, x_mid + self.view_m / 2)
        ax.set_ylim(y_hi / 2 + half_h, y_hi / 2 - half_h)     # y grows to the right of travel: downwards
        ax.set_facecolor("#3b7a3b")
        self.fig.set_facecolor("#3b7a3b")
        self.canvas.draw()
        rgba = np.asarray(self.canvas.buffer_rgba())
        return np.ascontiguousarray(rgba[..., :3])

    def close(self) -> None:
        self.fig.clear()
