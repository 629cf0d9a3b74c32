"""Readers on the real NGSIM Peachtree sample and on synthetic NGSIM .txt / UTE files."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from lagat import data as data_cli
from lagat.bench import synthetic_traffic, write_ngsim_txt
from lagat.formats import FEET
from lagat.readers import detect_format, read_trajectories
from lagat.schema import CANONICAL_COLUMNS, to_canonical

from fixtures_data import NGSIM_SAMPLE, ute_frame, write_csv


@pytest.fixture(scope="module")
def sample():
    return read_trajectories(NGSIM_SAMPLE)


@pytest.fixture(scope="module")
def raw_sample():
    return pd.read_csv(NGSIM_SAMPLE)


def test_sample_validates_and_keeps_recordings_apart(sample, raw_sample):
    df, rep = sample
    assert list(df.columns[: len(CANONICAL_COLUMNS)]) == CANONICAL_COLUMNS
    to_canonical(df, "sample")  # validates
    offsets = raw_sample["Global_Time"] - 100 * raw_sample["Frame_ID"]
    assert offsets.nunique() == 2
    # each recording period split by Direction (2 NB, 4 SB: both in both periods)
    assert rep.recordings == raw_sample.assign(o=offsets)[["o", "Direction"]].drop_duplicates().shape[0] == 4
    # tracks keyed by (recording, vehicle id): ids re-used across the two periods stay separate tracks
    assert rep.tracks == raw_sample.assign(o=offsets)[["o", "Vehicle_ID"]].drop_duplicates().shape[0]
    reused = set(raw_sample.loc[offsets == offsets.min(), "Vehicle_ID"]) & \
        set(raw_sample.loc[offsets == offsets.max(), "Vehicle_ID"])
    assert reused, "the sample re-uses vehicle ids across recordings (PROVENANCE)"
    vid = sorted(reused)[0]
    assert df.loc[df.vehicle_id == vid, "recording"].nunique() == 2
    assert rep.rows_read == len(raw_sample)
    # every row accounted for: read - dropped - rejected + interpolated = out
    assert rep.rows == rep.rows_read - rep.duplicates_dropped - sum(rep.rows_rejected.values()) \
        + rep.rows_interpolated
    assert rep.duplicates_dropped == 0  # the sample has no true duplicates


def test_sample_si_units_and_centre(sample, raw_sample):
    df, rep = sample
    off = rep.x_offset_m["peachtree"]
    first = int(np.flatnonzero(raw_sample.Direction == 2)[0])     # a northbound row (the file's +Local_Y)
    r = raw_sample.iloc[first]
    rec_rows = df[(df.vehicle_id == r.Vehicle_ID) & (df.frame == r.Frame_ID)]
    offsets = (raw_sample["Global_Time"] - 100 * raw_sample["Frame_ID"])
    rec_rows = rec_rows[rec_rows.recording.str.contains(str(offsets.iloc[first]))]
    assert len(rec_rows) == 1
    row = rec_rows.iloc[0]
    assert row.x == pytest.approx(r.Local_Y * FEET - r.v_length * FEET / 2 + off)
    assert row.y == pytest.approx(r.Local_X * FEET)
    assert row.v == pytest.approx(r.v_Vel * FEET)
    assert row.length == pytest.approx(r.v_length * FEET)
    assert df.x.min() == pytest.approx(0.0)
    assert rep.speed_range_mps[1] == pytest.approx(raw_sample.v_Vel.max() * FEET, abs=1e-3)
    assert (df.t == df.frame / 10).all()


def test_leader_gap_only_with_leader(sample):
    df, _ = sample
    assert (df.loc[df.leader_id == 0, "leader_gap"] == 0).all()


def test_header_case_does_not_matter(tmp_path, sample, raw_sample):
    low = raw_sample.rename(columns=str.lower)
    p = write_csv(low, tmp_path / "lower.csv")
    df, rep = read_trajectories(p)
    pd.testing.assert_frame_equal(df.reset_index(drop=True), sample[0].reset_index(drop=True))


def test_true_duplicates_dropped_and_counted(tmp_path, raw_sample, sample):
    dup = pd.concat([raw_sample, raw_sample.iloc[[5, 17, 300]]], ignore_index=True)
    df, rep = read_trajectories(write_csv(dup, tmp_path / "dup.csv"))
    assert rep.duplicates_dropped == 3
    assert len(df) == len(sample[0])
    # same track and frame but different values: rejected (first kept) with a reason, not "duplicate"
    conflict = raw_sample.iloc[[5]].copy()
    conflict["Local_X"] += 3.0
    df2, rep2 = read_trajectories(write_csv(pd.concat([raw_sample, conflict]), tmp_path / "c.csv"))
    assert rep2.duplicates_dropped == 0
    assert sum(rep2.rows_rejected.values()) == 1
    assert len(df2) == len(sample[0])


def test_detect_format(tmp_path):
    assert detect_format(NGSIM_SAMPLE) == "ngsim_csv"
    txt = tmp_path / "trajectories-0750am-0805am.txt"
    write_ngsim_txt(synthetic_traffic(5, frames=300, seed=1), txt)
    assert detect_format(txt) == "ngsim_txt"
    ute = write_csv(ute_frame([{"id": 1, "x0": 0, "v": 10, "lane": 1, "n": 30}]), tmp_path / "sqm_w2_seed1.csv")
    assert detect_format(ute) == "ute"


def test_ngsim_txt_roundtrip(tmp_path):
    table = synthetic_traffic(40, frames=600, seed=3)
    path = tmp_path / "us-101" / "trajectories-0750am-0805am.txt"
    path.parent.mkdir()
    write_ngsim_txt(table, path)
    df, rep = read_trajectories(path)
    assert set(df.location) == {"us-101"} and set(df.recording) == {"trajectories-0750am-0805am"}
    assert rep.frame_rate_hz == pytest.approx(10.0)
    merged = df.merge(table, on=["vehicle_id", "frame"], suffixes=("", "_true"))
    assert len(merged) == len(table) == len(df)
    off = rep.x_offset_m["us-101"]
    # written with 3 decimals in feet: error <= 0.0005 ft per value
    assert np.abs(merged.x - off - merged.x_true).max() < 0.01
    assert np.abs(merged.y - merged.y_true).max() < 0.001
    assert np.abs(merged.v - merged.v_true).max() < 0.01
    assert (merged.lane == merged.lane_true).all()
    # US-101 lane roles: merge lanes 6 and 7, lane_count = 8 (the paper's l_max)
    assert (df.lane_count == 8).all()
    assert (df.is_merge_lane == df.lane.isin([6, 7, 8])).all()


def test_ngsim_txt_location_option(tmp_path):
    path = tmp_path / "run_seed4.txt"
    write_ngsim_txt(synthetic_traffic(10, frames=300, seed=4, n_lanes=7), path)
    df, rep = read_trajectories(path)
    assert set(df.location) == {"run"}
    assert not df.is_merge_lane.any()          # the NGSIM layout has no merge column: said, not guessed
    assert any(n.startswith("no merge-lane information for run") for n in rep.notes)
    df, rep = read_trajectories(path, location="i-80", recording="r1")
    assert set(df.location) == {"i-80"} and set(df.recording) == {"r1"}
    assert (df.is_merge_lane == (df.lane == 7)).all() and not any("merge-lane" in n for n in rep.notes)
    df, rep = read_trajectories(path, merge_lanes=[3])
    assert (df.is_merge_lane == (df.lane == 3)).all() and not any("merge-lane" in n for n in rep.notes)


def test_ute_reader_and_derived_neighbours(tmp_path):
    tracks = [{"id": 1, "x0": 0.0, "v": 20.0, "lane": 2, "n": 96},
              {"id": 2, "x0": 30.0, "v": 20.0, "lane": 2, "n": 96},
              {"id": 3, "x0": 10.0, "v": 20.0, "lane": 1, "n": 96}]
    p = write_csv(ute_frame(tracks).drop(columns=[]), tmp_path / "sqm_w2_seed7.csv")
    df, rep = read_trajectories(p)
    assert set(df.location) == {"sqm_w2"} and set(df.recording) == {"sqm_w2_seed7"}
    assert rep.frame_rate_hz == pytest.approx(24.0)
    one = df[df.frame == df.frame.min() + 5].set_index("vehicle_id")
    assert one.loc[1, "leader_id"] == 2 and one.loc[2, "follower_id"] == 1
    assert one.loc[2, "leader_id"] == 0 and one.loc[3, "leader_id"] == 0
    assert one.loc[1, "leader_gap"] == pytest.approx(30.0)  # front-to-front, equal lengths
    assert any("derived" in n for n in rep.notes)
    assert (df.lane_count == 5).all()       # the site's 5 lanes (site table), not the 2 this file uses


def test_lane_count_of_a_site_the_table_does_not_know_is_noted(tmp_path):
    """Its lane_count is the highest lane used: a recording that leaves the top lane empty shifts lane/lane_count
    (lanes 1-2 used: lane 1 -> 0.5 where the road's 3 lanes give 0.333), so the report says where it came from."""
    tracks = [{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48}, {"id": 2, "x0": 0.0, "v": 20.0, "lane": 2, "n": 48}]
    df, rep = read_trajectories(write_csv(ute_frame(tracks), tmp_path / "myroad_seed1.csv"))
    assert (df.lane_count == 2).all()
    assert [n for n in rep.notes if "lane_count" in n] == [
        "lane_count of myroad (a site the readers do not know) is the highest lane number each recording uses: "
        "below the road's where a recording leaves its top lane empty"]
    _, known = read_trajectories(write_csv(ute_frame(tracks), tmp_path / "sqm_w2_seed1.csv"))
    assert not [n for n in known.notes if "lane_count" in n]


def test_ute_two_way_split_by_direction(tmp_path):
    tracks = [{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48, "direction": 1},
              {"id": 2, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48, "direction": 2}]
    df, rep = read_trajectories(write_csv(ute_frame(tracks), tmp_path / "sqm_w1.csv"))
    assert set(df.recording) == {"sqm_w1/dir1", "sqm_w1/dir2"}
    assert rep.recordings == 2
    # same position, different carriageways: never each other's leader
    assert (df.leader_id == 0).all()


def test_ute_alias_map(tmp_path):
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 10.0, "lane": 1, "n": 48}])
    f = f.rename(columns={"x-axis position(m)": "PosLong", "VehicleID": "Track"})
    p = write_csv(f, tmp_path / "rel2.csv")
    df, _ = read_trajectories(p, format="ute", aliases={"x": ["PosLong"], "vehicle_id": ["Track"]})
    assert set(df.vehicle_id) == {1}


@pytest.mark.parametrize("aliases, message", [
    ({"xpos": ["PosLong"]}, r"aliases \(--ute-alias\): unknown UTE field 'xpos' \(fields: vehicle_id, frame, time, "),
    ({"X": ["PosLong"]}, r"unknown UTE field 'X'"),
    ({"x": "PosLong"}, r"aliases\['x'\]: expected a list of column names, got 'PosLong'")])
def test_ute_aliases_of_no_field_are_refused_naming_the_fields(tmp_path, aliases, message):
    """An unknown field (a typo, another case) was ignored without a word and the file read as if no alias were
    given (only the --ute-alias flag checked the name); a string for the list was tried letter by letter."""
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 10.0, "lane": 1, "n": 48}])
    p = write_csv(f.rename(columns={"x-axis position(m)": "PosLong"}), tmp_path / "rel2.csv")
    with pytest.raises(ValueError, match=message):
        read_trajectories(p, format="ute", aliases=aliases)


def test_inspect_cli_json(capsys):
    assert data_cli.main(["inspect", str(NGSIM_SAMPLE), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("recordings", "tracks", "segments", "rows", "frame_rate_hz", "duplicates_dropped", "x_range_m",
              "y_range_m", "speed_range_mps", "accel_range_mps2"):
        assert k in out
    assert out["recordings"] == 4 and out["segments"] >= out["tracks"]
    assert out["x_range_m"][0] == 0.0
    assert data_cli.main(["inspect", str(NGSIM_SAMPLE)]) == 0
    assert "duplicates dropped" in capsys.readouterr().out


def test_inspect_cli_bad_file(tmp_path, capsys):
    p = tmp_path / "empty.txt"
    p.write_text("")
    assert data_cli.main(["inspect", str(p)]) == 2
    assert "empty file" in capsys.readouterr().err


def test_recorder_layouts_read_through_the_same_readers(tmp_path):
    """SUMO recordings (sim_bridge.record's NGSIM .txt and UTE CSV writers) need no special path."""
    record = pytest.importorskip("sim_bridge.record")
    from lagat.harmonise import derive_neighbours
    from sim_bridge import run_folder

    t = synthetic_traffic(30, frames=400, seed=2)
    t = derive_neighbours(t.assign(location="sqm_w2", recording="seed1", t=t.frame / 10))
    t = t.assign(lane_count=5, is_merge_lane=t.lane == 5)
    txt = tmp_path / "sqm_w2_seed1.txt"
    record.write_ngsim_txt(txt, record.ngsim_table(t))
    df, rep = read_trajectories(txt, x_offset=False)
    assert set(df.location) == {"sqm_w2"} and rep.rows == len(t)
    shift = int(t.frame.min()) - 1            # the recorder numbers Frame_ID from 1
    m = df.assign(frame=df.frame + shift).merge(t, on=["vehicle_id", "frame"], suffixes=("", "_t"))
    assert len(m) == len(t)
    assert np.abs(m.x - m.x_t).max() < 0.01 and (m.leader_id == m.leader_id_t).all()
    csv = tmp_path / "sqm_w2_seed1.csv"
    run_folder.atomic_write_df(csv, record.ute_table(t, {"seed1": 1}))
    df2, rep2 = read_trajectories(csv, x_offset=False)
    assert rep2.frame_rate_hz == pytest.approx(24.0)
    m2 = df2.assign(frame=df2.frame + int(t.frame.min())).merge(t, on=["vehicle_id", "frame"],
                                                               suffixes=("", "_t"))
    # 10 Hz -> 24 fps (recorder, linear) -> 10 Hz (reader, linear) is exact on straight constant-speed
    # tracks up to the recorder's 0.1 mm rounding; only each track's end frames can fall outside the
    # 24 fps span
    assert len(m2) == len(df2) >= len(t) - 2 * t.vehicle_id.nunique()
    assert np.abs(m2.x - m2.x_t).max() <= 0.5e-4 + 1e-9
    assert (m2.lane == m2.lane_t).all() and (m2.is_merge_lane == m2.is_merge_lane_t).all()


def test_ute_without_kinematics_keeps_each_row_its_own_leader_and_merge_flag(tmp_path):
    """Speeds derived from positions re-sort the rows; a frame-ordered file (as our recorder writes) must not
    hand one vehicle's leader id, gap or merge flag to another."""
    record = pytest.importorskip("sim_bridge.record")
    from lagat.harmonise import derive_neighbours

    t = synthetic_traffic(30, frames=200, seed=3)
    t = derive_neighbours(t.assign(location="sqm_w2", recording="seed1", t=t.frame / 10))
    t = t.assign(lane_count=5, is_merge_lane=t.lane == 5)
    full = record.ute_table(t, {"seed1": 1}).sort_values(["Frame", "VehicleID"], kind="stable")
    assert full["LeaderID"].ne(0).any() and full["IsMergeLane"].any()
    bare = full.drop(columns=["Speed(m/s)", "Acceleration(m/s2)"])
    cols = ["vehicle_id", "frame", "leader_id", "follower_id", "leader_gap", "is_merge_lane"]
    a, _ = read_trajectories(write_csv(full, tmp_path / "full.csv"), x_offset=False)
    b, rep = read_trajectories(write_csv(bare, tmp_path / "bare.csv"), x_offset=False)
    assert any("derived from positions" in n for n in rep.notes)
    pd.testing.assert_frame_equal(a[cols].sort_values(cols[:2]).reset_index(drop=True),
                                  b[cols].sort_values(cols[:2]).reset_index(drop=True))


def test_ute_true_duplicate_row_is_dropped_and_counted_not_a_time_error(tmp_path):
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48},
                   {"id": 2, "x0": 30.0, "v": 20.0, "lane": 1, "n": 48}])
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    df, rep = read_trajectories(write_csv(pd.concat([f, f.iloc[[5]]], ignore_index=True), tmp_path / "a/r.csv"))
    assert rep.duplicates_dropped == 1
    pd.testing.assert_frame_equal(df, read_trajectories(write_csv(f, tmp_path / "b/r.csv"))[0])


def test_ute_times_in_milliseconds_are_refused_naming_the_column(tmp_path):
    from lagat.report import DataError
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48}]).drop(columns=["Speed(m/s)", "Frame"])
    f["Time(s)"] *= 1000.0
    with pytest.raises(DataError, match=r"ms\.csv: column time: the median time step .* 41\.6667 s .*"
                                        r"milliseconds"):
        read_trajectories(write_csv(f, tmp_path / "ms.csv"))


def test_sample_directions_split_and_x_along_travel(sample, raw_sample):
    """Peachtree is two-way: its southbound rows (Direction 4) move towards -Local_Y. They are their own
    recording (scenes never mix directions) and mirrored so that x increases along travel, with the centre
    half a length behind the front along travel (was: mixed into the northbound recording, moving towards -x,
    the centre half a length ahead of the front)."""
    df, rep = sample
    off = rep.x_offset_m["peachtree"]
    s = df.sort_values(["recording", "vehicle_id", "frame"])
    same = (s.vehicle_id.to_numpy()[1:] == s.vehicle_id.to_numpy()[:-1]) & \
        (s.recording.to_numpy()[1:] == s.recording.to_numpy()[:-1])
    dx = pd.Series(np.diff(s.x.to_numpy())[same]).groupby(s.recording.to_numpy()[1:][same]).median()
    assert (dx >= 0).all(), dx
    sb = raw_sample[raw_sample.Direction == 4]
    assert len(sb) and raw_sample.Direction.nunique() == 2
    r = sb[sb.Vehicle_ID == 352].iloc[0]
    row = df[(df.vehicle_id == 352) & (df.frame == r.Frame_ID)]
    assert len(row) == 1 and row.recording.iloc[0].endswith("/dir4")
    assert row.x.iloc[0] == pytest.approx(-r.Local_Y * FEET - r.v_length * FEET / 2 + off)
    assert row.y.iloc[0] == pytest.approx(-r.Local_X * FEET)
    nb = df[df.recording.str.endswith("/dir2")]
    assert set(df.recording) == set(nb.recording) | set(df.loc[df.recording.str.endswith("/dir4"), "recording"])
    assert any("Direction" in n for n in rep.notes)


def test_ngsim_txt_reader_closes_the_file_it_sniffs(tmp_path):
    """The line-1 check opened the file without closing it (an "unclosed file" ResourceWarning per read)."""
    import gc
    import warnings
    path = tmp_path / "run_seed4.txt"
    write_ngsim_txt(synthetic_traffic(5, frames=300, seed=4), path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        read_trajectories(path, format="ngsim_txt")
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], [str(w.message) for w in caught]
