"""Online history buffer and batched prediction: identical to the offline scene code on the same frames."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from torch_geometric.data import Batch

from lagat.checkpoint import save_checkpoint
from lagat.model import LAGAT, ModelConfig
from lagat.samples import scene_windows
from lagat.scene import build_scene
from lagat.schema import HORIZON_STEPS
from sim_bridge import run_folder as rf
from sim_bridge.online import HistoryBuffer, OnlinePredictor, load_predictors, resolve_predictors
from sim_bridge.run import run
from sim_bridge.scenario import load_scenario

R_MAX = 30.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> dict[str, pd.DataFrame]:
    """Short real SUMO runs of a one-way and the two-way site (device off: only the frames matter here)."""
    out = {}
    for name in ("sqm_w2", "sqm_w1"):
        folder = tmp_path_factory.mktemp(name)
        cfg = load_scenario(name).with_overrides(duration_s=12.0, warmup_s=30.0, seed=5)
        run(cfg, folder, progress=False, ssm=False)
        out[name] = pd.read_parquet(folder / rf.TRAJECTORIES)
    return out


def _frames(df: pd.DataFrame):
    for _, g in df.groupby("frame", sort=True):
        yield {c: g[c].to_numpy() for c in g.columns}


def _with_segments(df: pd.DataFrame) -> pd.DataFrame:
    """Offline segments: a frame gap splits a track (what harmonisation does with a long gap)."""
    df = df.sort_values(["recording", "vehicle_id", "frame"]).reset_index(drop=True)
    new = (df["vehicle_id"].diff() != 0) | (df["frame"].diff() != 1) | (df["recording"] != df["recording"].shift())
    df["segment"] = new.groupby(df["vehicle_id"]).cumsum()
    return df


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained but real LA-GAT + ablation checkpoints (saved and loaded through lagat.checkpoint)."""
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("ckpt")
    for kind in ("lagat", "nolane", "lstm"):
        save_checkpoint(folder / f"{kind}_finetuned.pt", LAGAT(ModelConfig(kind=kind)), r_max=R_MAX)
    return folder


@pytest.mark.parametrize("site", ["sqm_w2", "sqm_w1"])
def test_online_scenes_and_predictions_equal_offline(recorded, models, site) -> None:
    df = _with_segments(recorded[site])
    offline: dict[int, list] = {}
    for _, frame, w, _ in scene_windows(df, stride=5):
        offline.setdefault(frame, []).append(w)
    assert offline, "no offline scenes: recording too short"
    predictors = load_predictors(resolve_predictors(["lagat", "nolane", "lstm", "cv", "ca"],
                                                    models / "lagat_finetuned.pt"))
    online = OnlinePredictor(predictors)
    buf = HistoryBuffer()
    compared = 0
    for frame in _frames(recorded[site]):
        buf.push(frame)
        f = int(frame["frame"][0])
        if f not in offline:
            assert f % 5 != 0 or len(buf.ready()) == 0
            continue
        wins = buf.windows()
        assert len(wins) == len(offline[f])   # one scene per carriageway (two on sqm_w1 once both fill)
        for (_, w_on), w_off in zip(wins, offline[f]):
            a, b = build_scene(w_off, R_MAX), build_scene(w_on, R_MAX)
            for key in a.keys():
                if key in ("fut", "fut_mask"):   # offline knows the future, online does not
                    continue
                same = torch.equal(a[key], b[key]) if torch.is_tensor(a[key]) else a[key] == b[key]
                assert same, (site, f, key)
        tick = online.predict(wins, f)
        assert not tick.failed
        ref = Batch.from_data_list([build_scene(w, R_MAX) for w in offline[f]])
        for p in predictors:
            want = p.predict(ref)
            for t, got in tick.raw[p.name].items():
                assert torch.equal(got, want[t]), (p.name, t)          # identical, not merely close
        compared += 1
    assert compared >= 10
    if site == "sqm_w1":
        assert max(len(v) for v in offline.values()) == 2   # both directions were predicted in one batch


@pytest.mark.parametrize("site", ["sqm_w2", "sqm_w1"])
def test_jit_models_predict_online_bit_for_bit_what_the_eager_models_predict_offline(recorded, models, site,
                                                                                   tmp_path) -> None:
    """``ModelPredictor.jit`` (opt-in ``--jit``, a frozen TorchScript trace): on the online scenes of real runs —
    every vehicle count of the ticks, both carriageways of sqm_w1 in one batch, a single vehicle — each model
    kind (and a constant-velocity-residual one: its trace reads ``last_vel``) predicts exactly what the eager
    model predicts on the offline scenes."""
    torch.manual_seed(1)
    save_checkpoint(tmp_path / "cvres.pt", LAGAT(ModelConfig(cv_residual=True)), r_max=R_MAX)
    spec = [*resolve_predictors(["lagat", "nolane", "lstm"], models / "lagat_finetuned.pt"), ("cvres", tmp_path / "cvres.pt")]
    eager, traced = load_predictors(spec), load_predictors(spec)
    assert all(p.jit() > 0 and p.jit() == p.jit_s for p in traced)     # idempotent
    with pytest.raises(ValueError, match="--compile and --jit exclude each other"):
        traced[0].compile()
    online = OnlinePredictor(traced)
    offline: dict[int, list] = {}
    for _, frame, w, _ in scene_windows(_with_segments(recorded[site]), stride=15):
        offline.setdefault(frame, []).append(w)
    buf, counts = HistoryBuffer(), set()
    for frame in _frames(recorded[site]):
        buf.push(frame)
        f = int(frame["frame"][0])
        if f in offline:
            tick = online.predict(buf.windows(), f)
            ref = Batch.from_data_list([build_scene(w, R_MAX) for w in offline[f]])
            counts.add(tick.n)
            for p in eager:
                with torch.inference_mode():
                    want = p.predict(ref)
                assert all(torch.equal(tick.raw[p.name][t], want[t]) for t in want), (site, f, p.name)
    single = build_scene(offline[max(offline)][0], R_MAX).subgraph(torch.tensor([0]))
    with torch.inference_mode():
        for e, t in zip(eager, traced):
            assert all(torch.equal(t.predict(single)[h], e.predict(single)[h]) for h in HORIZON_STEPS)
    assert len(counts) >= 3


@pytest.mark.slow
def test_compiled_model_predicts_what_the_eager_model_predicts(recorded, models) -> None:
    """``ModelPredictor.compile`` (opt-in ``--compile``): same outputs to float rounding on real scenes of both
    sites, batched and single, whatever the vehicle count (dynamic shapes, no recompiling per count)."""
    eager = load_predictors(resolve_predictors(["lagat"], models / "lagat_finetuned.pt"))[0]
    compiled = load_predictors(resolve_predictors(["lagat"], models / "lagat_finetuned.pt"))[0]
    assert compiled.compile() > 0 and compiled.compile() == compiled.compile_s   # idempotent
    counts = set()
    for site in ("sqm_w2", "sqm_w1"):
        scenes = [build_scene(w, R_MAX) for _, _, w, _ in scene_windows(_with_segments(recorded[site]), stride=7)]
        for batch in [*scenes, Batch.from_data_list(scenes[:5])]:
            counts.add(batch.num_nodes)
            with torch.inference_mode():
                want, got = eager.predict(batch), compiled.predict(batch)
            for t in want:
                assert torch.allclose(got[t], want[t], atol=1e-4, rtol=1e-4), (site, batch.num_nodes, t)
    assert len(counts) >= 5


@pytest.mark.slow
def test_compiled_model_does_not_recompile_on_the_loops_scenes(recorded, models) -> None:
    """``compile()`` warms up on the layouts the loop hands over: the main process's online scenes (time-major
    ``hist``, no inference tensors) and a worker's (contiguous, from numpy). Warmed up on contiguous scenes made
    under ``inference_mode``, the first real tick recompiled (1.1–2.8 s on sqm_w2)."""
    import torch._dynamo.config as dynamo_config
    from sim_bridge.predict_worker import _numpy, _scenes
    compiled = load_predictors(resolve_predictors(["lagat"], models / "lagat_finetuned.pt"))[0]
    compiled.compile()
    online = OnlinePredictor([compiled])
    buf, ticks = HistoryBuffer(), []
    for frame in _frames(recorded["sqm_w2"]):
        buf.push(frame)
        if buf.windows() and len(ticks) < 3:
            ticks.append(online.scene_batches(buf.windows()))
    assert ticks and ticks[0][R_MAX].hist.stride(0) != ticks[0][R_MAX].hist.shape[1] * 6   # time-major, as online
    scenes = [s for batches in ticks for s in (batches[R_MAX], _scenes(_numpy(batches))[R_MAX])]   # main, worker
    with dynamo_config.patch(error_on_recompile=True), torch.inference_mode():
        for scene in scenes:
            compiled.predict(scene)


def _frame(ids, x, y=None, frame=0, rec="r"):
    n = len(ids)
    y = np.full(n, 1.8) if y is None else np.asarray(y, float)
    return {"recording": np.full(n, rec, dtype=object), "vehicle_id": np.asarray(ids, np.int64),
            "frame": np.full(n, frame, np.int64), "t": np.full(n, frame * 0.1), "x": np.asarray(x, float), "y": y,
            "v": np.full(n, 10.0), "a": np.zeros(n), "lane": np.ones(n, np.int64), "lane_count": np.full(n, 2),
            "length": np.full(n, 4.5), "width": np.full(n, 1.8), "is_merge_lane": np.zeros(n, bool),
            "leader_id": np.zeros(n, np.int64), "follower_id": np.zeros(n, np.int64), "leader_gap": np.zeros(n)}


def test_history_needs_30_consecutive_frames_and_restarts_after_a_gap() -> None:
    buf = HistoryBuffer(capacity=2)          # small on purpose: slots are recycled and the buffer grows
    for k in range(29):
        buf.push(_frame([1, 2], [k, 50 + k], frame=k))
    assert len(buf.ready()) == 0
    buf.push(_frame([1, 2], [29, 79], frame=29))
    assert len(buf.ready()) == 2
    (_, w), = buf.windows()
    np.testing.assert_array_equal(w.hist[0, :, 0], np.arange(30.0))   # oldest first, last = frame t
    buf.push(_frame([2, 3, 4], [80, 0, 5], frame=30))                # 1 leaves, 3 and 4 enter
    buf.push(_frame([1, 2, 3, 4], [0, 81, 1, 6], frame=31))          # 1 is back: a new history
    assert buf.windows()[0][1].vehicle_id.tolist() == [2]
    for k in range(32, 61):
        buf.push(_frame([1, 2, 3, 4], [k, 50 + k, k, k + 5], frame=k))
    (_, w), = buf.windows()
    assert w.vehicle_id.tolist() == [1, 2, 3, 4]
    np.testing.assert_array_equal(w.hist[0, :, 0], np.r_[0.0, np.arange(32, 61)])


def test_duplicate_ids_in_a_frame_are_refused() -> None:
    with pytest.raises(ValueError, match="twice"):
        HistoryBuffer().push(_frame([1, 1], [0, 1]))


def test_unknown_or_missing_predictor_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown predictor"):
        resolve_predictors(["cv", "kalman"], tmp_path / "lagat_finetuned.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        resolve_predictors(["lstm"], tmp_path / "lagat_finetuned.pt")
    assert resolve_predictors(None, tmp_path / "lagat_finetuned.pt") == [("cv", None), ("ca", None)]
    best = tmp_path / "run" / "best.pt"                # lagat.train's output: no ablation beside it
    best.parent.mkdir()
    best.write_bytes(b"")
    assert resolve_predictors(None, best) == [("lagat", best), ("cv", None), ("ca", None)]
    ck = tmp_path / "elsewhere.pt"
    ck.write_bytes(b"")
    assert resolve_predictors(["lstm=" + str(ck), "cv"], tmp_path / "x.pt") == [("lstm", ck), ("cv", None)]
    with pytest.raises(ValueError, match="a checkpoint takes a model name"):
        resolve_predictors(["cv=" + str(ck)], tmp_path / "x.pt")
    for bad in ("ground_truth=", "9lives=", "two words="):
        with pytest.raises(ValueError, match="a checkpoint takes a model name"):
            resolve_predictors([bad + str(ck)], tmp_path / "x.pt")
    with pytest.raises(ValueError, match="lstm given twice"):
        resolve_predictors(["lstm=" + str(ck), "cv", "lstm=" + str(ck)], tmp_path / "x.pt")
    assert resolve_predictors(["ttc10=" + str(ck), "lstm=" + str(ck)], tmp_path / "x.pt") == [("ttc10", ck),
                                                                                            ("lstm", ck)]


def test_a_labelled_checkpoint_is_scored_beside_its_model_kind(recorded, models) -> None:
    """``LABEL=FILE``: the model kind comes from the checkpoint, the label names it in every table, so two
    checkpoints of one kind predict on the same ticks (here the no-lane-bias file under a label of its own)."""
    predictors = load_predictors(resolve_predictors(["nolane", "alt=" + str(models / "nolane_finetuned.pt")],
                                                    models / "lagat_finetuned.pt"))
    assert [p.name for p in predictors] == ["nolane", "alt"]
    assert predictors[1].model.config.kind == "nolane"
    buf = HistoryBuffer()
    for frame in _frames(recorded["sqm_w2"]):
        buf.push(frame)
    tick = OnlinePredictor(predictors).predict(buf.windows(), int(frame["frame"][0]))
    assert not tick.failed and set(tick.raw) == {"nolane", "alt"}
    for t in tick.raw["nolane"]:
        assert torch.equal(tick.raw["nolane"][t], tick.raw["alt"][t])
