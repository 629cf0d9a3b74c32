"""Harmonisation: 24 fps -> 10 Hz, gap fill / split, x offset, neighbours, quality filter."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lagat.quality import QualityConfig
from lagat.readers import read_trajectories

from fixtures_data import ute_frame, write_csv


def _read(tmp_path, tracks, name="site_seed1.csv", drop_frames=None, **opts):
    f = ute_frame(tracks)
    if drop_frames is not None:
        f = f[~f["Frame"].isin(drop_frames)]
    return read_trajectories(write_csv(f, tmp_path / name), **opts)


def test_constant_speed_24fps_resamples_to_exact_10hz(tmp_path):
    # starts off-grid (frame 5 = 0.2083 s) so that no 24 fps timestamp coincides with most grid points
    df, rep = _read(tmp_path, [{"id": 7, "x0": 12.0, "v": 27.5, "lane": 1, "f0": 5, "n": 241}])
    t0 = 5 / 24
    assert np.allclose(np.diff(df.t), 0.1)
    assert (df.t == df.frame / 10).all()
    assert df.frame.iloc[0] == 3 and df.t.iloc[-1] == pytest.approx(np.floor(245 / 24 * 10) / 10)
    expect = 12.0 + 27.5 * (df.t.to_numpy() - t0)
    assert np.abs(df.x.to_numpy() - expect).max() < 1e-9
    assert rep.rows_merged_by_resampling == 241 - len(df)
    assert rep.gaps_filled == 0 and rep.tracks_split == 0


def test_nearest_resampling_is_paper_eq5_and_off_grid(tmp_path):
    df, _ = _read(tmp_path, [{"id": 7, "x0": 12.0, "v": 27.5, "lane": 1, "f0": 5, "n": 241}],
                  resample="nearest")
    err = np.abs(df.x.to_numpy() - (12.0 + 27.5 * (df.t.to_numpy() - 5 / 24)))
    assert err.max() <= 27.5 / 48 + 1e-9   # the nearest 24 fps frame is at most 1/48 s away
    assert err.max() > 0.1                 # ...and therefore not on the grid
    assert df.frame.is_unique


def test_source_gap_is_not_bridged_by_resampling(tmp_path):
    # 24 fps frames 30..59 missing (1.25 s): grid points inside are not invented by the resampler,
    # the 10 Hz gap (> 3 frames) splits the track instead
    df, rep = _read(tmp_path, [{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 120}],
                    drop_frames=range(30, 60))
    assert rep.tracks_split == 1 and rep.segments == 2
    assert not ((df.t > 30 / 24 + 0.05) & (df.t < 59 / 24 - 0.05)).any()


def test_short_gap_interpolated_long_gap_splits(tmp_path):
    # a 10 Hz source through the same reader: a UTE file with fps 10 (time column = frame / 10)
    base = ute_frame([{"id": 1, "x0": 0.0, "v": 10.0, "lane": 1, "n": 60},
                      {"id": 2, "x0": 50.0, "v": 10.0, "lane": 2, "n": 60}], fps=10.0)
    gaps = base[~((base.VehicleID == 1) & base.Frame.between(10, 12)) &     # 3 missing: filled
                ~((base.VehicleID == 2) & base.Frame.between(20, 23))]      # 4 missing: split
    df, rep = read_trajectories(write_csv(gaps, tmp_path / "g.csv"))
    assert rep.gaps_filled == 1 and rep.rows_interpolated == 3
    assert rep.tracks_split == 1 and rep.tracks == 2 and rep.segments == 3
    one = df[df.vehicle_id == 1]
    assert len(one) == 60 and one.segment.eq(0).all()
    assert np.allclose(one.x.to_numpy() - one.x.iloc[0], 10.0 * np.arange(60) / 10)
    two = df[df.vehicle_id == 2]
    assert len(two) == 56 and set(two.segment) == {0, 1}
    assert rep.rows == rep.rows_read + rep.rows_interpolated


def test_max_gap_option(tmp_path):
    base = ute_frame([{"id": 1, "x0": 0.0, "v": 10.0, "lane": 1, "n": 60}], fps=10.0)
    f = base[~base.Frame.between(10, 12)]
    _, rep = read_trajectories(write_csv(f, tmp_path / "g.csv"), max_gap=2)
    assert rep.gaps_filled == 0 and rep.tracks_split == 1


def test_x_offset_makes_x_non_negative(tmp_path):
    df, rep = _read(tmp_path, [{"id": 1, "x0": -43.6, "v": 20.0, "lane": 1, "n": 48},
                               {"id": 2, "x0": 5.0, "v": 20.0, "lane": 1, "n": 48}], name="sqm_w2.csv")
    assert rep.x_offset_m == {"sqm_w2": pytest.approx(43.6)}
    assert df.x.min() == pytest.approx(0.0)
    raw, rep2 = _read(tmp_path, [{"id": 1, "x0": -43.6, "v": 20.0, "lane": 1, "n": 48}], name="b.csv",
                      x_offset=False)
    assert raw.x.min() == pytest.approx(-43.6)


def test_quality_filter_counts_what_it_removes(tmp_path):
    base = ute_frame([{"id": 1, "x0": 0.0, "v": 10.0, "lane": 1, "n": 40},
                      {"id": 2, "x0": 20.0, "v": 10.0, "lane": 1, "n": 40}], fps=10.0)
    base["LeaderID"] = np.where(base.VehicleID == 1, 2, 0)
    base["FollowerID"] = np.where(base.VehicleID == 2, 1, 0)
    base["LeaderDistance(m)"] = np.where(base.VehicleID == 1, 20.0, 0.0)
    base.loc[(base.VehicleID == 1) & (base.Frame == 5), "LeaderID"] = 99      # invalid leader id
    base.loc[(base.VehicleID == 1) & (base.Frame == 25), "LeaderDistance(m)"] = 900.0  # unreasonable
    p = write_csv(base, tmp_path / "q.csv")
    raw, rep_raw = read_trajectories(p)
    assert rep_raw.quality_removed == {} and len(raw) == 80       # raw stays the default
    df, rep = read_trajectories(p, quality=QualityConfig(max_headway_m=250.0))
    assert sum(rep.quality_removed.values()) == 2
    assert rep.quality_removed["leader id not present at that frame"] == 1
    # removed rows become 1-frame gaps, interpolated and counted
    assert rep.gaps_filled == 2 and len(df) == 80


def test_a_removed_record_refilled_by_gap_filling_keeps_no_invalid_leader(tmp_path):
    """The leader's track ends at frame 29 but the follower still names it at frame 30: the filter removes that
    record, gap filling puts it back with the leader of frame 29 copied, and that link is cleared."""
    base = ute_frame([{"id": 1, "x0": 0.0, "v": 10.0, "lane": 1, "n": 40},
                      {"id": 2, "x0": 20.0, "v": 10.0, "lane": 1, "n": 30}], fps=10.0)
    one = base.VehicleID == 1
    base["LeaderID"] = np.where(one & (base.Frame <= 30), 2, 0)
    base["FollowerID"] = np.where(~one, 1, 0)
    base["LeaderDistance(m)"] = np.where(base.LeaderID == 2, 20.0, 0.0)
    df, rep = read_trajectories(write_csv(base, tmp_path / "q.csv"), quality=QualityConfig())
    assert rep.quality_removed["leader id not present at that frame"] == 1 and rep.gaps_filled == 1
    assert rep.quality_removed["leader link cleared on interpolated rows (leader absent at that frame)"] == 1
    row = df[(df.vehicle_id == 1) & (df.frame == df.frame.min() + 30)].iloc[0]
    assert row.leader_id == 0 and row.leader_gap == 0.0
    assert len(df) == 70 and (df[df.vehicle_id == 1].leader_id.iloc[:30] == 2).all()


def test_feet_units_option_converts(tmp_path):
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 30.0, "lane": 1, "n": 48, "length": 15.0, "width": 6.0}])
    df, _ = read_trajectories(write_csv(f, tmp_path / "ft.csv"), units="ft")
    assert df.length.iloc[0] == pytest.approx(15 * 0.3048)
    assert df.v.iloc[0] == pytest.approx(30 * 0.3048)


def test_missing_kinematics_are_derived_and_noted(tmp_path):
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 15.0, "lane": 1, "n": 48}]).drop(
        columns=["Speed(m/s)", "Acceleration(m/s2)"])
    df, rep = read_trajectories(write_csv(f, tmp_path / "nok.csv"))
    assert np.allclose(df.v, 15.0) and np.allclose(df.a, 0.0, atol=1e-6)
    assert any("derived from positions" in n for n in rep.notes)


def test_backward_direction_is_an_error(tmp_path):
    from lagat.report import DataError
    f = ute_frame([{"id": 1, "x0": 100.0, "v": -15.0, "lane": 1, "n": 48}])
    f["Speed(m/s)"] = 15.0
    with pytest.raises(DataError, match="towards -x"):
        read_trajectories(write_csv(f, tmp_path / "back.csv"))


def test_mixed_real_sample_segments_match_independent_count():
    from fixtures_data import NGSIM_SAMPLE
    raw = pd.read_csv(NGSIM_SAMPLE)
    raw["rec"] = raw.Global_Time - 100 * raw.Frame_ID
    s = raw.sort_values(["rec", "Vehicle_ID", "Frame_ID"])
    same = (s.rec.diff() == 0) & (s.Vehicle_ID.diff() == 0)
    d = s.Frame_ID.diff()
    splits = int((same & (d > 4)).sum())
    filled = int((same & d.between(2, 4)).sum())
    _, rep = read_trajectories(NGSIM_SAMPLE)
    assert rep.tracks_split == splits and rep.gaps_filled == filled
    assert rep.rows_interpolated == int((d[same & d.between(2, 4)] - 1).sum())


def test_nan_lateral_records_dropped_then_interpolated(tmp_path):
    # the paper fills missing lateral records (<= 3 frames) by interpolation: with on_bad="drop" the NaN rows
    # are rejected (counted), and the 10 Hz gap they leave is interpolated (counted)
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 240, "y": 1.8}])
    f.loc[[100, 101, 102], "y-axis position(m)"] = np.nan
    df, rep = read_trajectories(write_csv(f, tmp_path / "nan_y.csv"), on_bad="drop")
    assert rep.rows_rejected == {"missing/NaN y-axis position(m)": 3}
    assert rep.tracks_split == 0 and rep.gaps_filled == 1 and rep.rows_interpolated >= 1
    assert np.allclose(np.diff(df.t), 0.1) and np.allclose(df.y, 1.8)
    assert np.abs(df.x - 20.0 * df.t).max() < 1e-9


def test_leader_gap_not_interpolated_across_a_leader_change(tmp_path):
    f = ute_frame([{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48}])
    f["LeaderID"] = np.where(f.Frame < 24, 5, 6)
    f["FollowerID"] = 0
    f["LeaderDistance(m)"] = np.where(f.Frame < 24, 10.0, 50.0)
    df, _ = read_trajectories(write_csv(f, tmp_path / "lc.csv"))
    assert set(np.round(df.leader_gap, 9)) == {10.0, 50.0}
