"""lagat/MergeZone-v0: registration through the entry point, check_env, episodes, determinism (real SUMO,
real LA-GAT: the reference checkpoint when present, else an untrained model of the same architecture)."""
from __future__ import annotations

import warnings
from importlib.metadata import entry_points
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import namespace, registry
from gymnasium.utils.env_checker import check_env

import sim_bridge.envs  # noqa: F401  (registers the envs: gymnasium 1.x does not load entry points)
from lagat.checkpoint import save_checkpoint
from lagat.model import LAGAT, ModelConfig
from lagat.predictors import REFERENCE_CHECKPOINT
from sim_bridge.envs.merge_zone import (EGO_FEATURES, FORECAST_FEATURES, NEIGHBOUR_FEATURES, REWARD_KEYS,
                                        EnvConfigError, MergeZoneEnv, make_vector_env)

ENV_ID = "lagat/MergeZone-v0"
FAST = {"warmup_s": 10.0, "duration_s": 8.0}
N_EGO, N_NB = len(EGO_FEATURES), len(NEIGHBOUR_FEATURES)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    if REFERENCE_CHECKPOINT.is_file():
        return REFERENCE_CHECKPOINT
    path = tmp_path_factory.mktemp("ckpt") / "lagat_finetuned.pt"
    return save_checkpoint(path, LAGAT(ModelConfig(kind="lagat")), r_max=30.0)


def lagat_env(checkpoint: Path, **kw) -> gym.Env:
    return gym.make(ENV_ID, checkpoint=str(checkpoint), **{**FAST, **kw})


def neighbours(obs: np.ndarray) -> np.ndarray:
    return obs[N_EGO:].reshape(-1, N_NB)


def run_episode(env: gym.Env, seed: int, actions: np.ndarray | None = None, max_steps: int = 10_000):
    """(observations, rewards, infos, terminated, truncated) of one episode; seeded random actions if None."""
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    observations, rewards, infos = [obs], [], [info]
    for k in range(max_steps):
        a = env.action_space.sample() if actions is None else actions[k % len(actions)]
        obs, r, term, trunc, info = env.step(a)
        observations.append(obs)
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            return np.stack(observations), np.array(rewards), infos, term, trunc
    raise AssertionError(f"episode did not end within {max_steps} steps")


def test_entry_point_registers_the_lagat_namespace() -> None:
    """The pyproject entry point, loaded as gymnasium 0.26-0.29 loaded plugins, registers the env."""
    eps = [ep for ep in entry_points(group="gymnasium.envs") if ep.name == "lagat"]
    assert len(eps) == 1, "package not installed (pip install -e .): no 'gymnasium.envs' entry point 'lagat'"
    saved = registry.pop(ENV_ID)
    try:
        with namespace(eps[0].name):
            eps[0].load()()
        assert registry[ENV_ID].entry_point == "sim_bridge.envs.merge_zone:MergeZoneEnv"
    finally:
        registry[ENV_ID] = saved


@pytest.mark.parametrize("options", [{}, {"predictor": "cv", "lane_change_action": True, "frames_per_action": 2}])
def test_check_env_on_every_lagat_env(checkpoint: Path, options: dict) -> None:
    ids = sorted(spec.id for spec in registry.values() if spec.namespace == "lagat")
    assert ENV_ID in ids
    for env_id in ids:
        env = gym.make(env_id, checkpoint=str(checkpoint), render_mode="rgb_array", warmup_s=5.0, duration_s=3.0,
                       **options)
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*Box observation space .*infinity")
                check_env(env.unwrapped)
        finally:
            env.close()


def test_random_policy_episode_with_lagat_forecasts(checkpoint: Path) -> None:
    env = lagat_env(checkpoint, render_mode="rgb_array")
    try:
        obs, rewards, infos, term, trunc = run_episode(env, seed=11)
        assert obs.shape[1] == N_EGO + 6 * N_NB and obs.dtype == np.float32
        assert all(env.observation_space.contains(o) for o in obs)
        for r, info in zip(rewards, infos[1:]):
            assert set(info["reward_terms"]) == set(REWARD_KEYS)
            assert r == pytest.approx(sum(info["reward_terms"].values()))
            assert (info["reward_terms"]["ttc"] < 0) == info["ttc_violation"]
            assert info["ttc_violation"] == (info["min_ttc_s"] < 1.5)
        last = infos[-1]
        reasons = [k for k in ("merged", "collision", "lane_end", "left") if last[k]]
        assert term == bool(reasons) and trunc == (not reasons)
        if trunc:
            assert last["episode_time_s"] >= FAST["duration_s"] - 1e-6
        nb = np.concatenate([neighbours(o) for o in obs])
        present, valid = nb[:, 0] > 0, nb[:, NEIGHBOUR_FEATURES.index("forecast_valid")] > 0
        assert present.any() and valid.any() and not (valid & ~present).any()
        fc = nb[:, [NEIGHBOUR_FEATURES.index(c) for c in FORECAST_FEATURES]]
        assert np.all(fc[~valid] == 0) and np.any(fc[valid] != 0)
        img = env.render()
        assert img.shape == (240, 960, 3) and img.dtype == np.uint8 and img.std() > 0
    finally:
        env.close()


def test_same_seed_and_actions_give_the_same_episode(checkpoint: Path) -> None:
    actions = np.random.default_rng(5).uniform(-1, 1, size=(400, 1)).astype(np.float32)
    env = lagat_env(checkpoint)
    try:
        a = run_episode(env, seed=21, actions=actions)
        b = run_episode(env, seed=21, actions=actions)     # reset on the same env restarts SUMO
        c = run_episode(env, seed=22, actions=actions)
    finally:
        env.close()
    fresh = lagat_env(checkpoint)
    try:
        d = run_episode(fresh, seed=21, actions=actions)
    finally:
        fresh.close()
    for other in (b, d):
        np.testing.assert_array_equal(a[0], other[0])
        np.testing.assert_array_equal(a[1], other[1])
        assert [i["reward_terms"] for i in a[2]] == [i["reward_terms"] for i in other[2]]
    assert len(a[0]) != len(c[0]) or not np.array_equal(a[0], c[0])


def test_unseeded_resets_follow_the_first_seed() -> None:
    seeds = []
    for _ in range(2):
        env = gym.make(ENV_ID, predictor="none", **FAST)
        try:
            seeds.append([env.reset(seed=5)[1]["sumo_seed"], env.reset()[1]["sumo_seed"], env.reset()[1]["sumo_seed"]])
        finally:
            env.close()
    assert seeds[0] == seeds[1] and seeds[0][0] == 5 and len(set(seeds[0])) == 3


def test_any_seed_gymnasium_takes_seeds_an_episode() -> None:
    """SB3's ``make_vec_env`` without a seed draws reset seeds up to 2**32 - 1 (``VecEnv.seed``): a seed at or above
    SUMO's 2**31 limit was refused ("SUMO needs 0 <= seed < 2**31"), so about half of such runs failed at their
    first reset. Now it seeds the env's generator, which draws the SUMO seed: same seed, same episode."""
    from sim_bridge.scenario import SEED_MAX
    env = gym.make(ENV_ID, predictor="none", warmup_s=2.0, duration_s=1.0)
    try:
        (obs_a, a), (obs_b, b) = env.reset(seed=2**32 - 1), env.reset(seed=2**32 - 1)
        c = env.reset(seed=2**31)[1]
        small = env.reset(seed=SEED_MAX)[1]
    finally:
        env.close()
    np.testing.assert_array_equal(obs_a, obs_b)
    assert a["sumo_seed"] == b["sumo_seed"] != c["sumo_seed"] and 0 <= a["sumo_seed"] <= SEED_MAX
    assert small["sumo_seed"] == SEED_MAX          # a seed SUMO takes is still its seed


def test_predictor_choice_changes_only_the_forecasts(checkpoint: Path) -> None:
    """Same seed and actions: SUMO's episode and the reward are the same; 'none' gives zero forecasts."""
    actions = np.zeros((1, 1), np.float32)
    runs = {}
    for pred in ("lagat", "cv", "none"):
        env = lagat_env(checkpoint, predictor=pred)
        try:
            runs[pred] = run_episode(env, seed=3, actions=actions)
        finally:
            env.close()
    fc_cols = [NEIGHBOUR_FEATURES.index(c) for c in ("forecast_valid", *FORECAST_FEATURES)]
    base = [k for k in range(N_NB) if k not in fc_cols]
    for pred in ("cv", "none"):
        assert runs[pred][0].shape == runs["lagat"][0].shape
        np.testing.assert_array_equal(runs[pred][1], runs["lagat"][1])
        np.testing.assert_array_equal(runs[pred][0][:, :N_EGO], runs["lagat"][0][:, :N_EGO])
        nb = lambda r: np.stack([neighbours(o) for o in r[0]])  # noqa: E731
        np.testing.assert_array_equal(nb(runs[pred])[..., base], nb(runs["lagat"])[..., base])
    none_nb = np.stack([neighbours(o) for o in runs["none"][0]])
    assert np.all(none_nb[..., fc_cols] == 0)
    lagat_fc, cv_fc = (np.stack([neighbours(o) for o in runs[p][0]])[..., fc_cols[1:]] for p in ("lagat", "cv"))
    assert not np.array_equal(lagat_fc, cv_fc)


def test_lane_end_without_a_lane_change_terminates_with_its_penalty(checkpoint: Path) -> None:
    """With agent lane changes on and never requested, the ego cannot merge: the episode ends at its lane end."""
    env = gym.make(ENV_ID, predictor="none", lane_change_action=True, ego_lane="w2_a_0", warmup_s=10.0,
                   duration_s=60.0)
    try:
        obs, rewards, infos, term, _ = run_episode(env, seed=1, actions=np.array([[0.5, 0.0]], np.float32))
    finally:
        env.close()
    last = infos[-1]
    assert term and last["lane_end"] and not last["merged"]
    assert last["reward_terms"]["lane_end"] == -5.0 and rewards[-1] < -4.0
    assert 140.0 < last["ego_x"] < 150.0      # w2_a_0 ends at x = 150 m
    x, dist = obs[:, EGO_FEATURES.index("x")], obs[:, EGO_FEATURES.index("dist_to_lane_end")]
    np.testing.assert_allclose(x[:-1] + dist[:-1], x[0] + dist[0], atol=1e-3)   # one fixed lane end
    assert dist[-2] < 5.0


def test_an_agent_lane_change_leaves_the_ego_at_its_speed_and_sumo_running() -> None:
    """One lane-change request (w2_a_0 -> w2_a_1, speed held): the ego then covers v·dt per step, crosses the
    junction onto w2_b_0 and ends at that lane's end. SUMO 1.28 moved it twice per step from the change on
    (x grew at 2 v·dt), then failed at the junction (FatalTraCIError "Request lateral offset ... for invalid
    lane") or segfaulted, in 1 of 4 random-policy episodes: the ego's action step was its vType's 0.5 s."""
    env = gym.make(ENV_ID, predictor="none", lane_change_action=True, ego_lane="w2_a_0", warmup_s=20.0,
                   duration_s=30.0)
    actions = np.zeros((400, 2), np.float32)
    actions[2, 1] = 1.0
    try:
        obs, _, infos, term, _ = run_episode(env, seed=1, actions=actions)
    finally:
        env.close()
    x = obs[:, EGO_FEATURES.index("x")].astype(float)
    v = np.array([i["ego_v"] for i in infos[1:-1]], float)
    np.testing.assert_allclose(np.diff(x)[:-1], v * 0.1, rtol=0.02)    # held speed: ballistic step = v·dt
    assert [infos[0]["ego_lane"], infos[-1]["ego_lane"]] == [5, 4] and x[-1] > 150.0    # past w2_a's end
    assert term and infos[-1]["lane_end"] and not infos[-1]["collision"]


def first_episode_with(event: str, seeds: range, actions: np.ndarray, **kw):
    """The first of ``seeds`` whose episode ends with ``info[event]`` (None if none does)."""
    env = gym.make(ENV_ID, predictor="none", **kw)
    try:
        for seed in seeds:
            run = run_episode(env, seed=seed, actions=actions)
            if run[2][-1][event]:
                return run
    finally:
        env.close()
    return None


def test_sumo_merges_the_ego_at_a_held_speed() -> None:
    run = first_episode_with("merged", range(1, 6), np.zeros((1, 1), np.float32), ego_lane="w2_a_1",
                             warmup_s=10.0, duration_s=60.0)
    assert run is not None, "SUMO merged the ego in none of 5 seeds at a held speed"
    _, rewards, infos, term, _ = run
    assert term and infos[-1]["reward_terms"]["merge"] == 2.0 and not infos[-1]["collision"]
    assert all(not i["merged"] for i in infos[:-1])
    assert infos[-1]["ego_lane"] <= 3       # sqm_w2: lanes 4 and 5 are the merge lanes


def test_full_throttle_collision_is_counted_and_terminates() -> None:
    run = first_episode_with("collision", range(1, 9), np.ones((1, 1), np.float32), ego_lane="w2_a_1",
                             warmup_s=20.0, duration_s=60.0)
    assert run is not None, "no collision in 8 full-throttle episodes"
    _, rewards, infos, term, _ = run
    assert term and infos[-1]["reward_terms"]["collision"] == -5.0 and rewards[-1] < -4.0
    assert not any(i["collision"] for i in infos[:-1])


def test_speed_command_is_applied_as_given() -> None:
    """Speed checks are off for the ego: v' = max(0, v + a·dt) exactly, also past the vType's accel/decel."""
    env = gym.make(ENV_ID, predictor="none", lane_change_action=True, ego_lane="w2_a_1", **FAST)
    rng = np.random.default_rng(3)
    try:
        _, info = env.reset(seed=4)
        for _ in range(40):
            a = float(rng.choice([-1.0, -0.5, 1.0]))
            v = info["ego_v"]
            _, _, term, trunc, info = env.step(np.array([a, 0.0], np.float32))
            assert info["ego_v"] == pytest.approx(max(0.0, v + a * (3.0 if a > 0 else 6.0) * 0.1), abs=1e-6)
            if term or trunc:
                break
    finally:
        env.close()


def test_second_env_takes_over_libsumo_and_the_first_refuses_to_step(checkpoint: Path) -> None:
    first = gym.make(ENV_ID, predictor="none", **FAST)
    second = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        first.reset(seed=1)
        second.reset(seed=1)
        with pytest.raises(RuntimeError, match="another MergeZoneEnv"):
            first.step(np.zeros(1, np.float32))
        second.step(np.zeros(1, np.float32))
    finally:
        first.close()
        second.close()



def test_make_vec_runs_each_env_in_its_own_process_with_distinct_reproducible_seeds() -> None:
    """gymnasium.make_vec's default mode (the env's vector_entry_point: async). It was SyncVectorEnv, two
    libsumo envs in one process: the second reset took the simulation from the first, whose step then raised."""
    def run(vec, seed) -> tuple[np.ndarray, list]:
        obs, info = vec.reset(seed=seed)
        out, seeds = [obs], [info["sumo_seed"].tolist()]
        for _ in range(12):      # FAST-like episodes of 1 s: one autoreset (next step) per sub-env
            obs, _, term, trunc, info = vec.step(np.zeros((2, 1), np.float32))
            out.append(obs)
            seeds.append(info["sumo_seed"].tolist())
        return np.stack(out), seeds
    vec = gym.make_vec(ENV_ID, num_envs=2, predictor="none", warmup_s=10.0, duration_s=1.0)
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        obs, seeds = run(vec, [3, 4])
        again, seeds_again = run(vec, [3, 4])
    finally:
        vec.close()
    np.testing.assert_array_equal(obs, again)
    assert seeds == seeds_again and seeds[0] == [3, 4]
    after_reset = seeds[-1]          # drawn by the autoreset from each sub-env's seeded generator
    assert len(set(after_reset)) == 2 and not set(after_reset) & {3, 4}
    assert not np.array_equal(obs[:, 0], obs[:, 1])


def test_step_and_render_after_close_say_the_env_was_closed() -> None:
    env = gym.make(ENV_ID, predictor="none", render_mode="rgb_array", **FAST)
    env.reset(seed=1)
    env.close()
    env.close()                                   # twice: no error
    with pytest.raises(RuntimeError, match=r"close\(\) was called"):
        env.step(np.zeros(1, np.float32))
    with pytest.raises(RuntimeError, match=r"close\(\) was called"):
        env.render()


def test_close_gives_torch_the_thread_count_it_had_before_the_env() -> None:
    """``torch_threads`` (1) holds while the env is open; it was left set for the rest of the process."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        env = gym.make(ENV_ID, predictor="cv", **FAST)
        env.reset(seed=1)
        assert torch.get_num_threads() == 1
        env.close()
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_two_envs_give_torch_its_own_thread_count_back_in_either_closing_order() -> None:
    """Each env put back the count it saw at its reset: the first env closed before the second left the first's
    ``torch_threads`` (1) for the process, not its own 3. Now the last env to close puts the process's count back."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        for order in ((0, 1), (1, 0)):
            envs = [gym.make(ENV_ID, predictor="cv", warmup_s=2.0, duration_s=1.0, torch_threads=n) for n in (1, 2)]
            for env in envs:
                env.reset(seed=1)
            assert torch.get_num_threads() == 2
            envs[order[0]].close()
            assert torch.get_num_threads() == 2, order      # an env is still open: its count holds
            envs[order[1]].close()
            assert torch.get_num_threads() == 3, order
    finally:
        torch.set_num_threads(before)


def test_an_env_collected_without_close_gives_torch_its_thread_count_back() -> None:
    """Only ``close()`` put the count back: an env dropped without it (a notebook's, rebound or deleted) left its
    ``torch_threads`` (1) for the rest of the process. Now its collection does, once no other env holds one."""
    import gc
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        first, second = (gym.make(ENV_ID, predictor="cv", **FAST) for _ in range(2))
        first.reset(seed=1)
        second.reset(seed=1)
        del first
        gc.collect()
        assert torch.get_num_threads() == 1                # the second env still holds its count
        del second
        gc.collect()
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_close_and_reset_cycles_add_no_finalizer_each() -> None:
    """The collection of an env is watched once: a watch registered at every reset after a close() piled up."""
    import weakref
    env = gym.make(ENV_ID, predictor="cv", warmup_s=2.0, duration_s=1.0)
    counts = []
    for seed in range(4):
        env.reset(seed=seed)
        env.close()
        counts.append(len(weakref.finalize._registry))
    assert counts[1:] == counts[:1] * 3


def test_an_action_of_the_wrong_size_is_refused_naming_the_action_space() -> None:
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        with pytest.raises(ValueError, match=r"action space .*lane_change_action=False: 1 component"):
            env.step(np.zeros(2, np.float32))
        env.step(np.full((1, 1), 5.0, np.float32))      # one value in any shape, clipped to the space: accepted
    finally:
        env.close()


def test_a_non_numeric_action_is_refused_naming_the_action_space() -> None:
    """A string, None or a dict was numpy's "could not convert string to float: 'a'" (or a TypeError about
    float()), and the string "0.5" was taken as 0.5: none said it was the action, nor what the space is."""
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        for bad in ("a", "0.5", None, {"accel": 1.0}, np.array([1 + 1j])):
            with pytest.raises(ValueError, match=r"MergeZoneEnv.step: action .* is not numeric; the action space"):
                env.step(bad)
        env.step([np.float64(0.5)])                     # any real number type is an action
    finally:
        env.close()


def test_an_env_once_reset_refuses_pickle_and_copy_and_a_fresh_one_pickles() -> None:
    """After reset, pickle / deepcopy failed with "cannot pickle 'module' object" (also what an AsyncVectorEnv's
    ``get_attr("unwrapped")`` raised), and ``copy.copy`` made a second env on the same simulation: closing the copy
    left the original's next step with SUMO's "A network was not yet constructed"."""
    import copy
    import pickle
    env = MergeZoneEnv(predictor="none", **FAST)
    try:
        assert pickle.loads(pickle.dumps(env)).config == env.config      # not reset: config and spaces only
        env.reset(seed=1)
        for dup in (pickle.dumps, copy.copy, copy.deepcopy):
            with pytest.raises(TypeError, match=r"MergeZoneEnv: cannot be pickled or copied once reset"):
                dup(env)
        env.step(np.zeros(1, np.float32))
    finally:
        env.close()


def test_a_step_that_sumo_fails_ends_the_episode() -> None:
    """A SUMO error inside step (here: its simulation closed behind the env's back) is raised, and the next step
    says the episode is over rather than driving the broken simulation again."""
    import libsumo
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        libsumo.close()
        with pytest.raises(libsumo.FatalTraCIError):
            env.step(np.zeros(1, np.float32))
        with pytest.raises(RuntimeError, match="no episode running"):
            env.step(np.zeros(1, np.float32))
        env.reset(seed=1)                                  # and a reset starts afresh
        env.step(np.zeros(1, np.float32))
    finally:
        env.close()


def test_an_env_whose_simulation_a_run_took_over_says_so_and_leaves_that_run_alone(tmp_path: Path) -> None:
    """libsumo runs one simulation per process and a start replaces the one loaded: after a ``sim_bridge.run``
    beside an open env, the env's step said only SUMO's "A network was not yet constructed"; it now says what took
    its simulation, its close() does not close another's, and a reset starts afresh."""
    from sim_bridge.run import run
    from sim_bridge.scenario import load_scenario
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        env.step(np.zeros(1, np.float32))
        cfg = load_scenario("sqm_w2").with_overrides(duration_s=2.0, warmup_s=1.0)
        assert run(cfg, tmp_path / "run", [], progress=False)["partial"] is False
        with pytest.raises(RuntimeError, match="another simulation of this process"):
            env.step(np.zeros(1, np.float32))
        env.reset(seed=1)
        env.step(np.zeros(1, np.float32))
    finally:
        env.close()


def test_a_sync_vector_env_says_how_to_vectorise() -> None:
    """Two libsumo envs in one process cannot both run: the one whose simulation was taken says to use
    processes (make_vec / AsyncVectorEnv), not only "call reset()", which would take it back again."""
    vec = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID, predictor="none", **FAST) for _ in range(2)])
    try:
        vec.reset(seed=[1, 2])
        with pytest.raises(RuntimeError, match="another MergeZoneEnv.*AsyncVectorEnv"):
            vec.step(np.zeros((2, 1), np.float32))
    finally:
        vec.close()

def test_a_vehicle_that_appears_during_an_agent_step_makes_no_ssm_event() -> None:
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        u = env.unwrapped
        ego = u._ego_id

        def frame(ids: list[int], xs: list[float]) -> dict:
            n = len(ids)
            return {"vehicle_id": np.array(ids, np.int64), "x": np.array(xs, float), "y": np.full(n, 5.0),
                    "v": np.full(n, 20.0), "recording": np.full(n, "r", dtype=object), "length": np.full(n, 4.5),
                    "width": np.full(n, 1.8)}
        # five frames per agent step: the ego and, from the second frame on, a vehicle 40 m behind at the same
        # speed (2 m per 0.1 s, as the ego): no conflict
        frames = [frame([ego], [100.0])] + [frame([ego, 99_999], [100.0 + 2 * k, 60.0 + 2 * k]) for k in range(1, 5)]
        u._ssm_prev, u._frame = frame([ego], [98.0]), frames[-1]
        res = u._ssm(frames)
        assert not res["ttc_violation"] and not res["drac_exceedance"] and res["min_ttc_s"] == np.inf
    finally:
        env.close()


def test_ttc_and_drac_penalties_count_the_frames_in_violation_not_the_whole_agent_step() -> None:
    """Five frames in one agent step, TTC < 1.5 s (and DRAC > 3.4 m/s²) in four of them: 0.4 s each, as five
    one-frame steps would score them (it was 0.5 s: the whole step when any frame breached)."""
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        u = env.unwrapped
        ego, lead = u._ego_id, 99_999

        def frame(k: int) -> dict:
            # ego 20 m/s, the leader 10 m/s ahead: bumper gap 15.3 − k m, TTC 1.53, 1.43, … s, DRAC 3.27, 3.50, …
            return {"vehicle_id": np.array([ego, lead], np.int64), "x": np.array([100.0 + 2 * k, 119.8 + k]),
                    "y": np.full(2, 5.0), "v": np.array([20.0, 10.0]), "recording": np.full(2, "r", dtype=object),
                    "length": np.full(2, 4.5), "width": np.full(2, 1.8)}
        frames = [frame(k) for k in range(5)]
        u._ssm_prev, u._frame = frame(-1), frames[-1]
        res = u._ssm(frames)
        assert res["ttc_violation_s"] == pytest.approx(0.4) and res["drac_exceedance_s"] == pytest.approx(0.4)
        assert res["min_ttc_s"] == pytest.approx(1.13) and res["ttc_violation"] and res["drac_exceedance"]
    finally:
        env.close()


def test_a_teleported_ego_ends_the_episode_with_its_penalty_not_as_an_exit(tmp_path: Path) -> None:
    """An ego that stands still is teleported by SUMO after time_to_teleport_s: an episode failure, not 'left'."""
    text = (Path(__file__).parents[1] / "scenarios" / "sqm_w2.toml").read_text()
    assert "time_to_teleport_s = 300.0" in text
    sc = tmp_path / "sqm_w2_teleport.toml"
    sc.write_text(text.replace('name = "sqm_w2"', 'name = "sqm_w2_teleport"')
                  .replace("time_to_teleport_s = 300.0", "time_to_teleport_s = 5.0"))
    env = gym.make(ENV_ID, scenario=str(sc), predictor="none", ego_lane="w2_a_1", warmup_s=10.0, duration_s=20.0)
    try:
        _, rewards, infos, term, trunc = run_episode(env, 1, np.full((1, 1), -1.0, np.float32))
    finally:
        env.close()
    last = infos[-1]
    assert term and not trunc and last["teleported"] and not last["left"]
    assert last["reward_terms"]["teleport"] == -5.0 and last["reward_terms"]["progress"] == 0.0
    assert not any(i["teleported"] for i in infos[:-1])


def test_step_after_a_failed_reset_is_refused_clearly() -> None:
    env = MergeZoneEnv(predictor="none", ego_lane="w2_c_0", **FAST)
    try:
        with pytest.raises(EnvConfigError):
            env.reset(seed=1)
        with pytest.raises(RuntimeError, match=r"reset\(\) failed\); call reset\(\)"):
            env.step(np.zeros(1, np.float32))
    finally:
        env.close()


def test_numpy_numbers_from_tuners_are_accepted() -> None:
    env = MergeZoneEnv(predictor="none", neighbours=np.int64(4), max_accel=np.float32(2.5), **FAST)
    try:
        assert env.observation_space.shape == (N_EGO + 4 * N_NB,) and env.config["max_accel"] == 2.5
    finally:
        env.close()


def test_ttc_and_drac_penalty_thresholds_are_the_scenarios_unless_set(tmp_path: Path) -> None:
    """A scenario's [ssm] thresholds (TTC 2.5 s, DRAC 2.0 m/s²) are the env's penalties (they were 1.5 / 3.4 whatever
    the scenario); an explicit config value still wins, and a shipped scenario keeps 1.5 / 3.4."""
    text = (Path(__file__).parents[1] / "scenarios" / "sqm_w2.toml").read_text()
    assert "thresholds = [1.5, 3.4, 2.0]" in text
    sc = tmp_path / "my_w2.toml"
    sc.write_text(text.replace("thresholds = [1.5, 3.4, 2.0]", "thresholds = [2.5, 2.0, 1.0]"))
    for kw, expected in (({"scenario": str(sc)}, (2.5, 2.0)), ({}, (1.5, 3.4)),
                         ({"scenario": str(sc), "ttc_threshold_s": 1.0, "drac_threshold_mps2": 5.0}, (1.0, 5.0))):
        env = MergeZoneEnv(predictor="none", **kw, **FAST)
        try:
            assert (env.config["ttc_threshold_s"], env.config["drac_threshold_mps2"]) == expected
        finally:
            env.close()


def test_an_env_dropped_without_close_does_not_block_the_next_and_reset_after_close_works() -> None:
    import gc
    first = gym.make(ENV_ID, predictor="none", **FAST)
    first.reset(seed=1)
    del first                                 # no close(): its simulation is orphaned
    gc.collect()
    env = gym.make(ENV_ID, predictor="none", **FAST)
    try:
        env.reset(seed=1)
        env.close()
        env.reset(seed=2)                     # a closed env can be reset again, with a folder of its own
        folder = env.unwrapped._tmp
        assert folder.is_dir()
        env.step(np.zeros(1, np.float32))
    finally:
        env.close()
    assert not folder.exists()                # and close() removes it


LEAVES_NOTHING = """
import os, sys, tempfile
import gymnasium as gym
import numpy as np
import sim_bridge.envs
KW = dict(predictor="none", warmup_s=2.0, duration_s=1.0)
MODE = dict(vectorization_mode=sys.argv[1]) if len(sys.argv) > 1 else {}

def left() -> list[str]:
    return sorted(n for n in os.listdir(tempfile.gettempdir()) if n.startswith("lagat_"))

def vector_env():
    vec = gym.make_vec("lagat/MergeZone-v0", num_envs=1, **MODE, **KW)
    vec.reset(seed=1)
    vec.step(np.zeros((1, 1), np.float32))
    assert left(), "no SUMO folder while the vector env runs"
    return vec

for end in ("close", "terminate", "drop"):
    vec = vector_env()
    vec.close() if end == "close" else vec.close(terminate=True) if end == "terminate" else None
    del vec
    assert not left(), f"after {end}: {left()}"
env = gym.make("lagat/MergeZone-v0", **KW)
env.reset(seed=1)
env.close()
assert not left(), f"after a single env's close: {left()}"
kept = vector_env()                      # both left open at exit
env = gym.make("lagat/MergeZone-v0", **KW)
env.reset(seed=1)
env.step(np.zeros(1, np.float32))
"""


@pytest.mark.parametrize("mode", [[], ["async"]], ids=["vector_entry_point", "async"])
def test_vector_and_single_envs_leave_no_folder_after_close_or_at_exit(tmp_path: Path, mode: list[str]) -> None:
    """gymnasium kills an AsyncVectorEnv's workers (close(terminate=True), collection without close, daemons at
    exit) before their envs' clean-up runs: each sub-env left its SUMO folder in the temp dir. Now the vector
    env's main process removes them (make_vec's default, the env's vector entry point), and with
    vectorization_mode="async" (gymnasium's own AsyncVectorEnv, which left them) each worker removes its own when
    SIGTERM ends it. In a subprocess, to see what is left after it exits."""
    import os
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-c", LEAVES_NOTHING, *mode], env={**os.environ, "TMPDIR": str(tmp_path)},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not [p.name for p in tmp_path.glob("lagat_*")], "left after exit without close"


def test_a_missing_temp_dir_is_refused_naming_the_key(tmp_path: Path) -> None:
    for make in (MergeZoneEnv, make_vector_env):
        with pytest.raises(EnvConfigError, match=r"'temp_dir': .*nowhere is not a folder"):
            make(predictor="none", temp_dir=str(tmp_path / "nowhere"))


@pytest.mark.parametrize("kw, key", [
    ({"warmup": 5}, "warmup"), ({"predictor": "lstm_x"}, "predictor"), ({"neighbours": 0}, "neighbours"),
    ({"max_decel": -1.0}, "max_decel"), ({"checkpoint": "/no/such.pt"}, "checkpoint"),
    ({"scenario": "nowhere"}, "scenario"), ({"render_size": (10, 10)}, "render_size"),
    ({"lane_change_action": 1}, "lane_change_action"), ({"scenario": None}, "scenario"),
    ({"checkpoint": 5}, "checkpoint"), ({"ego_lane": 3}, "ego_lane"),
])
def test_bad_config_names_the_key(kw: dict, key: str) -> None:
    with pytest.raises(EnvConfigError, match=key):
        MergeZoneEnv(**kw)


def test_bad_ego_lane_is_refused_at_reset_with_the_valid_lanes() -> None:
    env = MergeZoneEnv(predictor="none", ego_lane="w2_c_0", **FAST)
    try:
        with pytest.raises(EnvConfigError, match=r"ego_lane.*w2_a_0"):
            env.reset(seed=1)
    finally:
        env.close()


def user_net_scenario(folder: Path, net: Path, routes: Path) -> Path:
    """A scenario TOML running a user's own net and routes file."""
    path = folder / "user.toml"
    path.write_text(f'name = "user"\nnet = "{net}"\nroutes_file = "{routes}"\nduration_s = 100.0\n')
    return path


@pytest.mark.parametrize("site", ["bent_20", "bent_-40", "angled_ramp"])
def test_dist_to_lane_end_is_sumos_driving_distance_on_a_bend_and_an_angled_ramp(tmp_path: Path, site: str) -> None:
    """The ego on a user net's on-ramp, never changing lanes: at every step dist_to_lane_end is SUMO's driving
    distance from its front to the end of the acceleration lane the ramp runs into (was: a difference of
    canonical x, up to 7.3 m short on a 20° left bend, 1.9 m short to 2.0 m long on a 40° right one, 3.6 m short
    on a straight road with the ramp at an angle: x is the road's left-edge arc length or its axis, not a lane's
    length)."""
    import libsumo
    from loop_nets import build_angled_ramps_net, build_bent_net, write_bent_routes, write_ramps_routes
    if site == "angled_ramp":
        net, routes = build_angled_ramps_net(tmp_path), write_ramps_routes(tmp_path / "r.rou.xml")
    else:
        net = build_bent_net(tmp_path, int(site.split("_")[1]))
        routes = write_bent_routes(tmp_path / "r.rou.xml", main_per_hour=600.0, ramp_per_hour=100.0)
    env = MergeZoneEnv(scenario=str(user_net_scenario(tmp_path, net, routes)), predictor="none", ego_lane="on_0",
                       ego_vtype="car", lane_change_action=True, warmup_s=5.0, duration_s=40.0)
    cap = env.config["lane_end_cap_m"]
    got, want = [], []
    try:
        obs, _ = env.reset(seed=1)
        for _ in range(400):
            got.append(obs[EGO_FEATURES.index("dist_to_lane_end")])
            want.append(min(cap, libsumo.vehicle.getDrivingDistance("lagat_ego", "m2", libsumo.lane.getLength("m2_0"))))
            obs, _, term, trunc, info = env.step(np.zeros(2, np.float32))
            if term or trunc:
                break
    finally:
        env.close()
    assert info["lane_end"] and not info["merged"] and min(want) < 5.0
    np.testing.assert_allclose(got, want, atol=0.01)


def test_the_default_ego_of_a_routes_file_scenario_is_its_first_passenger_vtype(tmp_path: Path) -> None:
    """A user's scenario keeps its vTypes in its routes file: without ``ego_vtype`` the ego is the first passenger
    vType there (was: SUMO's DEFAULT_VEHTYPE, 5 m long, not the user's 4.5 m car)."""
    import libsumo
    from loop_nets import build_angled_ramps_net, write_ramps_routes
    from sim_bridge.envs.merge_zone import default_ego_vtype
    from sim_bridge.scenario import ScenarioConfig
    mixed = tmp_path / "mixed.rou.xml"
    mixed.write_text('<routes><vType id="lorry" vClass="truck"/><vTypeDistribution id="d">'
                     '<vType id="sedan" probability="1"/></vTypeDistribution></routes>')
    assert default_ego_vtype(ScenarioConfig(name="u", net="n", duration_s=1.0, routes_file=str(mixed))) == "sedan"
    net, routes = build_angled_ramps_net(tmp_path), write_ramps_routes(tmp_path / "r.rou.xml")
    env = MergeZoneEnv(scenario=str(user_net_scenario(tmp_path, net, routes)), predictor="none", ego_lane="on_0",
                       warmup_s=2.0, duration_s=5.0)
    try:
        env.reset(seed=1)
        assert libsumo.vehicle.getTypeID("lagat_ego") == "car"
        assert libsumo.vehicle.getLength("lagat_ego") == pytest.approx(4.5)
    finally:
        env.close()


def test_a_vector_env_of_the_trained_model_starts_and_steps(checkpoint: Path, tmp_path: Path) -> None:
    """gymnasium makes one env in the main process first (for the spaces): its model loading ran torch's OpenMP
    pool, and each worker then forked from that process hung for ever in its own model's ``load_state_dict``
    (the vector env of the default predictor never started; ``predictor="none"`` loads no model). Workers are
    spawned now."""
    import os
    import signal
    import subprocess
    import sys
    script = tmp_path / "vec.py"
    script.write_text("import numpy as np\nfrom sim_bridge.envs.merge_zone import make_vector_env\n"
                      "if __name__ == '__main__':\n"
                      f"    vec = make_vector_env(1, checkpoint={str(checkpoint)!r}, warmup_s=10.0, duration_s=1.0)\n"
                      "    obs, _ = vec.reset(seed=3)\n"
                      "    obs, *_ = vec.step(np.zeros((1, 1), np.float32))\n"
                      "    vec.close()\n"
                      "    print('stepped', obs.shape)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)      # its own group: a hung worker is ended with it
    try:
        out, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("the vector env did not start within 90 s (a worker hung)")
    assert proc.returncode == 0 and "stepped (1," in out, err[-2000:]
