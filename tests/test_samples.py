"""Samples: windows, futures and masks, seeded vehicle splits, R_max, cache, scenes == build_scene."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from lagat.bench import synthetic_traffic, write_ngsim_txt
from lagat.readers import read_trajectories
from lagat.samples import R_MAX_PERCENTILE, assign_splits, load_dataset, scene_windows
from lagat.scene import build_scene

from fixtures_data import NGSIM_SAMPLE


@pytest.fixture(scope="module")
def ngsim_txt(tmp_path_factory):
    p = tmp_path_factory.mktemp("d") / "us-101_trajectories-a.txt"
    write_ngsim_txt(synthetic_traffic(80, frames=700, seed=5, road_m=300.0), p)
    return p


@pytest.fixture(scope="module")
def ds(ngsim_txt, tmp_path_factory):
    return load_dataset(ngsim_txt, cache_dir=tmp_path_factory.mktemp("cache"), progress=False)


def test_splits_disjoint_seeded_and_proportional(ds, ngsim_txt):
    table = ds.split_table
    assert not table.duplicated(["location", "recording", "vehicle_id"]).any()
    counts = table.part.value_counts()
    n = len(table)
    assert counts["train"] == round(0.70 * n) and counts["train"] + counts["val"] == round(0.85 * n)
    df, _ = read_trajectories(ngsim_txt)
    again = assign_splits(df, "70/15/15", 0)
    assert (again.part.map({0: "train", 1: "val", 2: "test"}).to_numpy() == table.part.to_numpy()).all()
    other = assign_splits(df, "70/15/15", 1)
    assert (other.part.to_numpy() != again.part.to_numpy()).any()
    two = assign_splits(df, "70/30", 0)
    assert set(two.part) == {0, 1}


def test_targets_follow_split_and_context_stays(ds):
    val_ids = set(ds.split_table.loc[ds.split_table.part == "val", "vehicle_id"])
    seen_context = False
    for d in ds.scenes("val"):
        ids = d.vehicle_id.numpy()
        assert (d.target_mask.numpy() == np.isin(ids, list(val_ids))).all()
        assert d.target_mask.any()
        seen_context |= bool((~d.target_mask).any())
    assert seen_context, "non-target vehicles stay in the graphs as context"
    total = sum(int(d.target_mask.sum()) for p in ds.parts for d in ds.scenes(p))
    assert total <= len(ds.packed["split_code"])


def test_windows_futures_and_masks_match_the_table(ngsim_txt, ds):
    df, _ = read_trajectories(ngsim_txt)
    key = df.set_index(["vehicle_id", "frame"])[["x", "y"]]
    frames = ds.packed["scene_frame"].numpy()
    assert (frames % 10 == 0).all()
    short = 0
    for s in range(0, len(ds), 7):
        d = ds.scene(s)
        t = int(frames[s])
        for n in range(d.num_nodes):
            vid = int(d.vehicle_id[n])
            hist_frames = [(vid, f) for f in range(t - 29, t + 1)]
            assert all(k in key.index for k in hist_frames), "nodes have the full 30-frame history"
            assert np.allclose(d.hist[n, :, 0].numpy(), key.loc[hist_frames, "x"].to_numpy(), atol=1e-3)
            mask = d.fut_mask[n].numpy()
            present = np.array([(vid, t + k) in key.index for k in range(1, 51)])
            assert (mask == present).all()
            if mask.any():
                fut = key.loc[[(vid, t + k) for k in np.flatnonzero(mask) + 1]].to_numpy()
                assert np.allclose(d.fut[n][mask].numpy(), fut - d.last_pos[n].numpy(), atol=1e-3)
            short += int(0 < mask.sum() < 50)
    assert short > 0, "vehicles leaving the road have shorter, masked futures"


def test_a_future_ends_where_the_track_splits(tmp_path):
    """A gap longer than the readers fill starts a new segment; NGSIM re-uses ids, so the frames after it may be
    another vehicle: they are not the future of a window before the gap (the closed loop ends it alike)."""
    t = synthetic_traffic(6, frames=300, seed=1, road_m=2000.0)
    vid = int(t.vehicle_id.iloc[0])
    frames = t.loc[t.vehicle_id == vid, "frame"]
    cut = int(frames.min()) + 60
    gap = (t.vehicle_id == vid) & t.frame.between(cut + 1, cut + 10)      # 10 frames missing: > max_gap 3
    p = tmp_path / "us-101_gap.txt"
    write_ngsim_txt(t[~gap], p)
    df, rep = read_trajectories(p)
    assert rep.tracks_split == 1
    seen = False
    for _, frame, w, _ in scene_windows(df, stride=1):
        if frame > cut or vid not in w.vehicle_id:
            continue
        mask = w.future_mask[list(w.vehicle_id).index(vid)]
        assert not mask[cut - frame:].any(), (frame, np.flatnonzero(mask))
        assert mask[:cut - frame].all()
        seen |= frame > cut - 50
    assert seen


def test_short_tracks_are_never_nodes(ngsim_txt, ds):
    df, _ = read_trajectories(ngsim_txt)
    first = df.groupby("vehicle_id").frame.min()
    all_ids = np.concatenate([ds.scene(s).vehicle_id.numpy() for s in range(len(ds))])
    node_frames = np.repeat(ds.packed["scene_frame"].numpy(), np.diff(ds.packed["node_ptr"].numpy()))
    assert (node_frames - first.loc[all_ids].to_numpy() >= 29).all()


def test_r_max_is_p95_of_training_leader_gaps(ngsim_txt, ds):
    df, _ = read_trajectories(ngsim_txt)
    train = ds.split_table.loc[ds.split_table.part == "train", "vehicle_id"]
    g = df[df.vehicle_id.isin(train) & (df.leader_id != 0) & (df.leader_gap > 0)].leader_gap
    assert ds.r_max == pytest.approx(np.percentile(g, R_MAX_PERCENTILE))


def test_given_r_max_is_used(ngsim_txt, tmp_path):
    d = load_dataset(ngsim_txt, r_max=7.5, cache_dir=tmp_path, progress=False)
    assert d.r_max == 7.5 and d.provenance["r_max_source"] == "given"


def test_dataset_scenes_equal_build_scene(ngsim_txt, ds):
    df, _ = read_trajectories(ngsim_txt)
    for k, (_, frame, w, _) in enumerate(scene_windows(df, 10)):
        if k % 9:
            continue
        ref = build_scene(w, ds.r_max)
        got = ds.scene(k)
        assert int(ds.packed["scene_frame"][k]) == frame
        for name in ("hist", "edge_index", "edge_attr", "last_pos", "fut", "fut_mask", "vehicle_id"):
            assert torch.equal(getattr(ref, name), getattr(got, name)), name


def test_cache_roundtrip_and_key(ngsim_txt, tmp_path):
    a = load_dataset(ngsim_txt, cache_dir=tmp_path, progress=False)
    files = list(tmp_path.glob("*.pt"))
    assert len(files) == 1
    blob = torch.load(files[0], weights_only=True)
    assert blob["provenance"]["files"][0]["sha256"] == a.provenance["files"][0]["sha256"]
    b = load_dataset(ngsim_txt, cache_dir=tmp_path, progress=False)
    for k, v in a.packed.items():
        assert torch.equal(v, b.packed[k]), k
    pd.testing.assert_frame_equal(a.split_table, b.split_table)
    assert b.report.rows == a.report.rows
    load_dataset(ngsim_txt, cache_dir=tmp_path, stride=5, progress=False)
    assert len(list(tmp_path.glob("*.pt"))) == 2          # settings are part of the key
    assert not list(tmp_path.glob("*.tmp"))              # atomic write leaves no temp file


def test_the_same_file_under_another_site_name_is_not_served_from_the_cache(ngsim_txt, tmp_path):
    """The readers take location and recording from the path (the site's lane roles decide the merge lanes):
    a copy of the same bytes elsewhere is another dataset."""
    (tmp_path / "plain").mkdir()
    other = tmp_path / "plain" / "trajectories-a.txt"
    other.write_bytes(ngsim_txt.read_bytes())
    a = load_dataset(ngsim_txt, cache_dir=tmp_path / "c", progress=False)
    b = load_dataset(other, cache_dir=tmp_path / "c", progress=False)
    assert a.recordings == ["us-101/us-101_trajectories-a"]
    assert b.recordings == ["trajectories-a/trajectories-a"]
    assert len(list((tmp_path / "c").glob("*.pt"))) == 2


def test_a_corrupt_cache_file_is_rebuilt_with_a_warning(ngsim_txt, tmp_path):
    a = load_dataset(ngsim_txt, cache_dir=tmp_path, progress=False)
    (cache,) = tmp_path.glob("*.pt")
    cache.write_bytes(cache.read_bytes()[:1000])          # e.g. the disk filled while another job wrote it
    with pytest.warns(UserWarning, match=rf"{cache.name}: unreadable dataset cache"):
        b = load_dataset(ngsim_txt, cache_dir=tmp_path, progress=False)
    assert all(torch.equal(v, b.packed[k]) for k, v in a.packed.items())
    assert torch.load(cache, weights_only=True)["key"]      # written again, whole


def test_the_default_cache_is_the_users_not_the_working_directorys(ngsim_txt, tmp_path, monkeypatch):
    """The default was .cache/lagat under the working directory: the same data loaded from two folders was built
    twice, into a .cache/ left in each. Now it is $XDG_CACHE_HOME/lagat-merge-testbed (else
    ~/.cache/lagat-merge-testbed), or $LAGAT_CACHE_DIR (the tests' own, see conftest.py), read when loading."""
    monkeypatch.delenv("LAGAT_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    for cwd in ("a", "b"):
        (tmp_path / cwd).mkdir()
        monkeypatch.chdir(tmp_path / cwd)
        load_dataset(ngsim_txt, progress=False)
        assert not list((tmp_path / cwd).iterdir())
    (cache,) = (tmp_path / "xdg" / "lagat-merge-testbed").glob("scenes-*.pt")     # one, read by the second load
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    load_dataset(ngsim_txt, progress=False)
    assert (tmp_path / "home" / ".cache" / "lagat-merge-testbed" / cache.name).is_file()
    monkeypatch.setenv("LAGAT_CACHE_DIR", str(tmp_path / "mine"))
    load_dataset(ngsim_txt, progress=False)
    assert (tmp_path / "mine" / cache.name).is_file()


def test_a_cache_folder_that_cannot_be_written_is_a_warning_not_an_error(ngsim_txt, tmp_path):
    """A cache is only a shortcut: a folder that cannot be made (here under a file; a read-only home) was a
    NotADirectoryError / PermissionError traceback once the scenes were built."""
    (tmp_path / "notes.txt").write_text("the user's")
    with pytest.warns(UserWarning, match=r"notes\.txt/c/scenes-\w+\.pt: dataset cache not written"):
        d = load_dataset(ngsim_txt, cache_dir=tmp_path / "notes.txt" / "c", progress=False)
    assert len(d) and (tmp_path / "notes.txt").read_text() == "the user's"


def test_70_30_split_parts(ngsim_txt, tmp_path):
    d = load_dataset(ngsim_txt, split="70/30", cache_dir=None, progress=False)
    assert d.parts == ("train", "val")
    with pytest.raises(KeyError):
        d.scenes("test")
    assert len(d.scenes("train")) and len(d.scenes("val"))


def test_real_sample_loads(tmp_path):
    d = load_dataset(NGSIM_SAMPLE, cache_dir=tmp_path, progress=False)
    assert d.report.recordings == 4   # 2 periods x 2 directions
    s = d.summary()
    assert s["train"]["target_nodes"] > 0 and s["scenes"] == len(d)
    # vehicles of both recordings that share an id stay different split keys
    assert d.split_table.groupby("vehicle_id").recording.nunique().max() == 2


def test_chunked_gathering_equals_one_chunk(ngsim_txt):
    df, _ = read_trajectories(ngsim_txt)
    big = list(scene_windows(df, 10, chunk_scenes=10**6))
    small = list(scene_windows(df, 10, chunk_scenes=3))
    assert len(big) == len(small) > 3
    for (r1, f1, w1, n1), (r2, f2, w2, n2) in zip(big, small):
        assert (r1, f1) == (r2, f2) and (n1 == n2).all()
        assert np.array_equal(w1.hist, w2.hist) and np.array_equal(w1.future_mask, w2.future_mask)


def test_bench_functions_measure_something():
    from lagat.bench import bench_dataset, bench_scene_graph
    g = bench_scene_graph(n_vehicles=30, repeats=3)
    assert g["vehicles"] == 30 and g["edges"] > 0 and g["build_scene_median_ms"] > 0
    d = bench_dataset(n_rows=20_000)
    assert d["rows"] > 10_000 and d["scenes"] > 0 and d["read_harmonise_rows_per_s"] > 0


def test_bench_graphs_stops_on_ctrl_c_in_one_line(tmp_path):
    """Ctrl-C during the dataset build was a KeyboardInterrupt traceback; now one line, exit 130, the complete
    scene-graph line kept and the temporary NGSIM file gone."""
    import os
    import signal
    import subprocess
    import sys
    import time
    temp = tmp_path / "tmp"
    temp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "lagat.bench", "graphs", "--vehicles", "20", "--repeats", "5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "TMPDIR": str(temp)})
    try:
        first = proc.stdout.readline()          # the scene-graph figures: the 1M-row dataset build has begun
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert first.startswith("scene graph, 20 vehicles") and out == "", (first, out)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines() == ["interrupted (Ctrl-C): the scene-graph line above is complete, the dataset "
                                        "build not measured"], err
    assert [p.name for p in temp.iterdir() if not p.name.startswith("torchinductor")] == []   # torch's own cache
