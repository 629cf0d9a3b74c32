"""Top-down ``rgb_array`` frames of the merge zone (matplotlib Agg, no display needed).

Lanes are the network's recorded lanes, junction-internal ones included, as polygons of their shapes in
the canonical frame (``LaneMap.to_canonical``; x along travel to the right, y from the left road edge
downwards); merge-type lanes are tinted. Vehicles are their canonical boxes; the ego is red, the
predictor's forecast centres at 1/3/5 s are dots.
"""
from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle

from sim_bridge.network import LaneMap

MERGE_COLOUR, MAIN_COLOUR = "#c9c2a6", "#9a9a9a"


def lane_polygons(lane_map: LaneMap) -> list[tuple[int, bool, np.ndarray]]:
    """``(carriageway, is_merge, polygon [P, 2] canonical)`` of every recorded lane."""
    import sumolib
    net = sumolib.net.readNet(str(lane_map.net_file), withInternal=True)
    out = []
    for lid, info in lane_map.lanes.items():
        if not info.record:
            continue
        lane = net.getLane(lid)
        shp = np.asarray(lane.getShape(), float)[:, :2]
        if len(shp) < 2:
            continue
        x, y = lane_map.to_canonical(shp, np.full(len(shp), info.carriageway))
        pts = np.column_stack([x, y])
        seg = np.diff(pts, axis=0)
        seg /= np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
        tangent = np.vstack([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) * lane.getWidth() / 2
        out.append((info.carriageway, info.is_merge, np.vstack([pts + normal, (pts - normal)[::-1]])))
    return out


class TopDownRenderer:
    """One figure reused for every frame; ``draw`` returns ``uint8 [H, W, 3]``."""

    def __init__(self, lane_map: LaneMap, size: tuple[int, int], view_m: float, dpi: int = 100) -> None:
        self.lanes = lane_polygons(lane_map)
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
        polys = [(merge, p) for c, merge, p in self.lanes if c == cw]
        pts = np.vstack([p for _, p in polys]) if polys else np.zeros((1, 2))
        x_mid = float(pts[:, 0].mean())
        ego = np.flatnonzero(frame["vehicle_id"] == ego_id)
        shown = np.ones(len(frame["vehicle_id"]), dtype=bool)
        if len(ego):
            e = int(ego[0])
            x_mid = float(frame["x"][e]) + self.view_m / 6   # ego at one third of the view
            shown = frame["recording"] == frame["recording"][e]
        for merge, p in polys:
            ax.add_patch(Polygon(p, closed=True, facecolor=MERGE_COLOUR if merge else MAIN_COLOUR,
                                 edgecolor="white", lw=0.6))
        for r in np.flatnonzero(shown):
            vid = int(frame["vehicle_id"][r])
            L, W = float(frame["length"][r]), float(frame["width"][r])
            colour = "#d62728" if vid == ego_id else "#1f5fa8"
            ax.add_patch(Rectangle((frame["x"][r] - L / 2, frame["y"][r] - W / 2), L, W, facecolor=colour))
            fc = forecasts.get(vid)
            if fc is not None and vid != ego_id:
                ax.plot(fc[:, 0], fc[:, 1], ".", color="#ff9f1c", ms=3)
        y_hi = float(pts[:, 1].max())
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
