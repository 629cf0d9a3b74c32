"""File layouts of the recorded datasets: real NGSIM and UTE layouts, and the ones our simulator writes.

Shared by the readers (``lagat.data``) and the recorder (``sim_bridge.record``) so that a SUMO recording
is read through exactly the same code as real data.
"""
from __future__ import annotations

FEET = 0.3048  # m per ft

# NGSIM original per-recording files, e.g. trajectories-0750am-0805am.txt: 18 whitespace columns, no header.
# Units: ft, ft/s, ft/s^2; Global_Time in ms; Local_X lateral / Local_Y longitudinal of the FRONT centre.
NGSIM_TXT_COLUMNS: list[str] = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following",
    "Space_Headway", "Time_Headway",
]

# NGSIM combined open-data CSV (data.transportation.gov): 25 columns with a header whose case varies
# (v_length vs v_Length); mixes the 15-min recordings of a site, told apart by Global_Time - 100*Frame_ID.
NGSIM_CSV_COLUMNS: list[str] = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "O_Zone", "D_Zone", "Int_ID",
    "Section_ID", "Direction", "Movement", "Preceding", "Following", "Space_Headway", "Time_Headway",
    "Location",
]
NGSIM_TIME_HEADWAY_STOPPED = 9999.99

# UTE SQM style CSV (metres, 24 fps). Canonical name -> accepted spellings (first one is what we write).
# Release-dependent names are handled by passing another alias map to the reader.
UTE_ALIASES: dict[str, list[str]] = {
    "vehicle_id": ["VehicleID", "vehicle_id", "id", "Vehicle_ID"],
    "frame": ["Frame", "frame", "FrameID", "frame_id"],
    "time": ["Time(s)", "time", "t"],
    "x": ["x-axis position(m)", "x", "LongitudinalPosition(m)"],
    "y": ["y-axis position(m)", "y", "LateralPosition(m)"],
    "speed": ["Speed(m/s)", "speed", "v"],
    "accel": ["Acceleration(m/s2)", "acceleration", "acc", "a"],
    "lane": ["LaneID", "lane_id", "lane"],
    "length": ["VehicleLength(meter)", "length", "VehicleLength(m)"],
    "width": ["VehicleWidth(meter)", "width", "VehicleWidth(m)"],
    "vclass": ["VehicleType", "type", "vclass"],
    "leader_id": ["LeaderID", "leader_id", "PrecedingID"],
    "follower_id": ["FollowerID", "follower_id", "FollowingID"],
    "leader_gap": ["LeaderDistance(m)", "leader_distance", "SpaceHeadway(m)"],
    "direction": ["Direction", "direction"],
    "is_merge_lane": ["IsMergeLane", "is_merge_lane"],
}
UTE_FPS = 24.0


def ute_field_problem(field: object) -> str | None:
    """Why ``field`` names no UTE field (a key of ``UTE_ALIASES``), listing those; None: it names one. The
    reader's ``aliases=`` and the ``--ute-alias`` flag share this check: the reader ignored an unknown one."""
    if field in UTE_ALIASES:
        return None
    return f"unknown UTE field {field!r} (fields: {', '.join(UTE_ALIASES)})"
# What the recorder writes, in order: the first alias of each entry.
UTE_WRITE_COLUMNS: list[str] = [names[0] for names in UTE_ALIASES.values()]
# Conventions of our UTE-style files: positions of the vehicle centre; x along travel; y from the left road
# edge of the carriageway; LaneID 1 = leftmost; LeaderID/FollowerID 0 = none; Direction 1/2 splits
# a two-way site; VehicleType 1 motorcycle, 2 car, 3 truck (NGSIM v_Class codes).
