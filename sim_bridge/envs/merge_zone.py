"""``lagat/MergeZone-v0``: drive one vehicle from a merge lane through the merge, with prediction in the loop.

Episode: SUMO runs the scenario (``sim_bridge.simulation.Simulation``, the same steppable simulation the
run loop uses) for ``warmup_s``; the ego is then inserted at the upstream end of a merge / acceleration /
on-ramp lane (roles from ``sim_bridge.network.LaneMap``; lanes at the start of a route of the scenario) and
the agent controls its longitudinal acceleration. SUMO's speed safety checks are off for the ego
(``speedMode 0``), so the command is applied as given and the agent can cause conflicts and collisions.
Lane changes are SUMO's (its lane-change model merges the ego once a gap is acceptable), or the agent's
when ``lane_change_action`` is on.

Observation (flat float32 Box, layout in ``EGO_FEATURES`` / ``NEIGHBOUR_FEATURES``): ego kinematics, then
the K nearest vehicles of the ego's carriageway relative to the ego, each with the predictor's forecast of
its centre at 1/3/5 s relative to the ego's CURRENT position. Forecasts come from the closed loop's
``HistoryBuffer`` + ``OnlinePredictor`` (one batched forward pass over the whole scene per agent step, the
scene graphs of ``lagat.scene.build_scene``); a neighbour without a full 3 s history has no forecast
(``forecast_valid`` 0, zeros). ``predictor="none"`` keeps the same shape with zero forecasts.

Reward = Σ config weight × term (HighwayEnv style, weights signed), terms in ``info["reward_terms"]``:
``progress`` (metres along the road this step / 100), ``ttc`` and ``drac`` (seconds of this step in
violation, counted frame by frame), ``collision``, ``lane_end`` (the ego reached the end of its lane without
merging: SUMO holds it there, an infeasible stop), ``teleport`` (SUMO teleported the ego after it stood still
for the scenario's ``time_to_teleport_s``: an episode failure, not an exit) and ``merge`` (1 on the step the
ego has finished its lane change onto a main lane: on it, centre within ``merge_lateral_tol_m`` of the lane
centre — SUMO switches the lane id half-way).
TTC / DRAC come from ``lagat.ssm.ssm_events`` on the SIMULATED positions of this step's frames (ego and the
vehicles within ``ssm_radius_m``; the ego as follower and as leader), not on the forecasts, so the reward is
the same whichever predictor feeds the observation: ablations change only what the agent sees.
Collisions are SUMO's (``simulation.getCollidingVehiclesIDList``).

Terminated: merged, collision, lane end, teleport, or the ego left the study area; truncated after
``duration_s``.
``reset(seed=s)`` restarts SUMO with ``--seed s`` (``reset()`` draws the next SUMO seed from the env's
seeded generator, as does a seed above SUMO's 2**31 - 1): the same seed and actions give the same episode.
libsumo runs one simulation per process, so one env instance at a time may be open per process (use
``AsyncVectorEnv`` for several).
"""
from __future__ import annotations

import dataclasses
import multiprocessing
import numbers
import os
import shutil
import signal
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lagat.schema import HORIZON_STEPS
from lagat.ssm import ssm_events
from sim_bridge.scenario import SEED_MAX, ScenarioConfig, SSMSettings, load_scenario
from sim_bridge.sumo_backend import BackendError, check_backend

EGO_ID = "lagat_ego"
EGO_ROLES = frozenset({"merge", "acceleration", "onramp"})   # lanes an ego can start on and merge from
EGO_FEATURES = ("v", "a", "x", "y", "lane", "lane_count", "on_merge_lane", "dist_to_lane_end")
FORECAST_FEATURES = tuple(f"{c}_{h // 10}s" for h in HORIZON_STEPS for c in ("dx", "dy"))
NEIGHBOUR_FEATURES = ("present", "dx", "dy", "dv", "dlane", "on_merge_lane", "length", "forecast_valid",
                      *FORECAST_FEATURES)
PREDICTOR_NAMES = ("lagat", "nolane", "lstm", "cv", "ca", "none")
REWARD_KEYS = {"progress": "progress_reward", "ttc": "ttc_reward", "drac": "drac_reward",
               "collision": "collision_reward", "lane_end": "lane_end_reward", "merge": "merge_reward",
               "teleport": "teleport_reward"}

_OWNER: "weakref.ref[MergeZoneEnv] | None" = None   # the env that holds this process's libsumo
_SIGTERM_PID: int | None = None                    # the process whose SIGTERM removes its envs' folders
_SIGTERM_CLEANUPS: list[weakref.finalize] = []     # those folders' removals


class TorchThreads:
    """Torch's thread count while envs of this process are open: the first env to set it records the process's
    own count, the last one to close puts it back, in whatever order they close (each env had put back the count
    it saw at its reset, so closing the first env before the second left the first one's ``torch_threads``). An env
    collected without ``close()`` lets go too: its count stayed for the rest of the process (a notebook that dropped
    its env trained on one thread afterwards)."""

    def __init__(self) -> None:
        self._holders: weakref.WeakSet = weakref.WeakSet()
        self._watched: weakref.WeakSet = weakref.WeakSet()   # envs whose collection is watched (one finalizer each)
        self._original: int | None = None     # the process's own count while envs hold theirs

    def hold(self, env: object, threads: int) -> None:
        """``threads`` for ``env`` (the latest reset's count holds while several envs are open)."""
        import torch
        from sim_bridge.online import set_torch_threads
        if self._original is None:
            self._original = torch.get_num_threads()
        if env not in self._watched:        # once per env, not per close() + reset()
            weakref.finalize(env, self._put_back_unheld)      # collected without close()
            self._watched.add(env)
        self._holders.add(env)
        set_torch_threads(threads)

    def release(self, env: object) -> None:
        """``env`` closed: the last holder to go puts the process's own count back."""
        if env not in self._holders:
            return
        self._holders.discard(env)
        self._put_back_unheld()

    def _put_back_unheld(self) -> None:
        """The process's own count back once no env holds one (a collected env is no longer in the set)."""
        if self._original is not None and not any(True for _ in self._holders):
            import torch
            torch.set_num_threads(self._original)
            self._original = None


_TORCH_THREADS = TorchThreads()


class EnvConfigError(ValueError):
    """A bad MergeZone config value; the message names the key."""


class MergeZoneEnv(gym.Env):
    """Merge-zone driving with LA-GAT (or a baseline) forecasts of the neighbours in the observation."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """Every config key with its default (HighwayEnv style: user options are merged into this)."""
        return {
            "scenario": "sqm_w2",          # scenario name in scenarios/ or a .toml path
            "predictor": "lagat",          # lagat|nolane|lstm|cv|ca|none, LABEL=CHECKPOINT, LABEL=module.path:attribute
            "checkpoint": None,            # LA-GAT checkpoint (default results/reference/lagat_finetuned.pt)
            "warmup_s": 30.0,              # SUMO time before the ego is inserted
            "duration_s": 40.0,            # episode length (truncation) after the ego's insertion
            "frames_per_action": 1,        # 0.1 s SUMO steps per agent step
            "neighbours": 6,               # K nearest vehicles in the observation
            "neighbour_radius_m": 100.0,   # farther vehicles are not observed (padding)
            "ssm_radius_m": 100.0,         # vehicles around the ego that enter the TTC / DRAC check
            "ttc_threshold_s": None,       # None = the scenario's [ssm] TTC threshold (1.5 s without one)
            "drac_threshold_mps2": None,   # None = the scenario's [ssm] DRAC threshold (3.4 m/s² without one)
            "max_accel": 3.0,              # action +1 → +max_accel m/s²
            "max_decel": 6.0,              # action -1 → -max_decel m/s²
            "lane_change_action": False,   # add a lane-change request (2nd action component)
            "ego_lane": None,              # SUMO lane id; None = one of the merge lanes, drawn per episode
            "ego_vtype": None,             # vType id for the ego; None = the scenario's first passenger type
                                           # (of its routes_file where it has one)
            "ego_depart_speed": "max",     # SUMO departSpeed (word or m/s)
            "insert_timeout_s": 30.0,      # give up when SUMO cannot insert the ego for this long
            "lane_end_margin_m": 1.0,      # this close to the end of its lane without merging = lane end
            "merge_lateral_tol_m": 0.3,    # merged = on a main lane, centre this close to the lane centre
            "lane_end_cap_m": 300.0,       # dist_to_lane_end on a main lane (and its cap)
            "progress_reward": 1.0,        # per 100 m along the road
            "ttc_reward": -1.0,            # per second with TTC < threshold (ego as follower or leader)
            "drac_reward": -1.0,           # per second with DRAC > threshold
            "collision_reward": -5.0,
            "lane_end_reward": -5.0,
            "teleport_reward": -5.0,       # SUMO teleported the stuck ego (it stood for time_to_teleport_s)
            "merge_reward": 2.0,
            "torch_threads": 1,            # > 1: start Python with OMP_WAIT_POLICY=PASSIVE set, or idle OpenMP
                                           # threads spin at every wait (libgomp reads it when torch loads)
            "sumo_warnings": False,        # SUMO's console warnings (emergency braking etc.)
            "sumo_backend": "libsumo",     # libsumo | traci (a sumo server over TraCI) | gui (sumo-gui, to watch;
                                           # sumo-rl's use_gui=True; needs a display)
            "render_size": (960, 240),     # rgb_array width, height in pixels
            "render_view_m": 120.0,        # length of road shown around the ego
            "temp_dir": None,              # folder for the env's SUMO files folder; None = the system temp dir
        }

    def __init__(self, config: dict[str, Any] | None = None, render_mode: str | None = None, **options: Any) -> None:
        super().__init__()
        self.config = merge_config(self.default_config(), {**(config or {}), **options})
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise EnvConfigError(f"render_mode {render_mode!r}: valid values are None, 'rgb_array'")
        self.render_mode = render_mode
        cfg = self.config
        self.scenario = episode_scenario(cfg)
        # the scenario's thresholds; a measure it leaves out takes the scenario defaults' (SSMSettings)
        thr = {**dict(zip(SSMSettings.measures, SSMSettings.thresholds)),
               **dict(zip(self.scenario.ssm.measures, self.scenario.ssm.thresholds))}
        for key, measure in (("ttc_threshold_s", "TTC"), ("drac_threshold_mps2", "DRAC")):
            if cfg[key] is None:
                cfg[key] = float(thr[measure])
        self.dt = self.scenario.step_s * cfg["frames_per_action"]
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt, 6)}   # one frame per agent step
        self.predictors = load_env_predictors(cfg["predictor"], cfg["checkpoint"])
        k = cfg["neighbours"]
        n_obs = len(EGO_FEATURES) + k * len(NEIGHBOUR_FEATURES)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        n_act = 2 if cfg["lane_change_action"] else 1
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self._tmp: Path | None = None
        self._cleanup: weakref.finalize | None = None
        self._sim = None
        self._preempted = False
        self._superseded = False
        self._closed = False
        self._renderer = None
        self._ego_lanes: list[str] | None = None
        self._routes: dict[str, str] = {}
        self._hops: dict[tuple[str, str], float] = {}

    # ---------------------------------------------------------------------------------------------- episode
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._done = True               # until this reset succeeds: step() after a failed reset is refused
        if options:
            raise EnvConfigError(f"reset(options=...) is not used (got keys {sorted(options)}); "
                                 "give config keys when making the env")
        self._start_sumo(self._sumo_seed(seed))
        self._choose_ego_lane()
        self._warm_up()
        self._insert_ego()
        self._t0 = self._sim.time
        ego = self._ego_row(self._frame)
        self._predict()
        info = self._info(ego, {k: 0.0 for k in REWARD_KEYS}, ssm={}, flags={})
        self._ssm_prev = self._frame
        self._done = False
        return self._observation(ego, self._lane_end_distance(ego)), info

    def _sumo_seed(self, seed: int | None) -> int:
        """SUMO's ``--seed`` for this reset: ``seed`` itself where SUMO takes it, else a draw of the generator
        ``super().reset`` just seeded (or left running, for ``seed=None``). gymnasium takes any seed >= 0 and SB3's
        ``make_vec_env`` without a seed draws them up to 2**32 - 1, past SUMO's 32-bit int (``SEED_MAX``)."""
        if seed is not None and seed <= SEED_MAX:
            return int(seed)
        return int(self.np_random.integers(0, SEED_MAX))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._drop_superseded()
        if self._sim is None:
            raise RuntimeError(f"MergeZoneEnv.step: no simulation ({self._no_simulation_reason()}); call reset()")
        if self._done:
            raise RuntimeError("MergeZoneEnv.step: no episode running (it ended, or reset() failed); call reset()")
        raw = np.asarray(action)
        if raw.dtype.kind not in "biuf":
            # named here: numpy's "could not convert string to float" did not say it was the action (and took
            # the string "0.5" as 0.5)
            raise ValueError(f"MergeZoneEnv.step: action {action!r} is not numeric; the action space is "
                             f"{self.action_space}")
        action = raw.astype(np.float32)
        if action.size != self.action_space.shape[0]:
            # named here: numpy's "cannot reshape array of size 2 into shape (1,)" did not say which setting
            # decides the size (a policy made for the other lane_change_action setting is the usual cause)
            raise ValueError(f"MergeZoneEnv.step: action of shape {action.shape}, the action space is "
                             f"{self.action_space} (lane_change_action={self.config['lane_change_action']}: "
                             f"{self.action_space.shape[0]} component(s))")
        action = action.reshape(self.action_space.shape)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"MergeZoneEnv.step: non-finite action {action}")
        try:
            return self._play(action)
        except BaseException:
            # SUMO (or the predictor) failed part-way through the step: the simulation is in no state to go on
            # from, so the episode is over and a further step says so instead of driving the broken simulation
            self._done = True
            raise

    def _play(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One agent step of a checked action: apply it, advance SUMO, score the result."""
        accel = self._accel(float(np.clip(action[0], -1.0, 1.0)))
        if self.config["lane_change_action"]:
            self._request_lane_change(float(action[1]))
        prev_x = float(self._frame["x"][self._ego_row(self._frame)])
        frames, collision, teleported = self._advance(accel)
        ego = None if teleported else self._ego_row(self._frame)
        left = ego is None and not teleported
        ssm = {} if ego is None else self._ssm(frames)
        lane_end = None if ego is None else self._lane_end_distance(ego)   # once a step: observation and flag
        flags = {"collision": collision, "left": left, "teleported": teleported,
                 "merged": ego is not None and self._merged(ego),
                 "lane_end": lane_end is not None and lane_end <= self.config["lane_end_margin_m"]}
        if ego is None:           # left, or teleported (a jump SUMO made is no progress)
            ego_x = prev_x
        else:
            ego_x = float(self._frame["x"][ego])
            self._predict()
        terms = {"progress": (ego_x - prev_x) / 100.0,
                 "ttc": ssm.get("ttc_violation_s", 0.0),
                 "drac": ssm.get("drac_exceedance_s", 0.0),
                 "collision": float(collision), "lane_end": float(flags["lane_end"]),
                 "merge": float(flags["merged"]), "teleport": float(teleported)}
        weighted = {k: self.config[REWARD_KEYS[k]] * v for k, v in terms.items()}
        terminated = bool(collision or left or teleported or flags["merged"] or terms["lane_end"])
        truncated = (not terminated) and self._sim.time - self._t0 >= self.config["duration_s"] - 1e-9
        self._done = terminated or truncated
        obs = self._last_obs if ego is None else self._observation(ego, lane_end)
        self._ssm_prev = self._frame
        return obs, float(sum(weighted.values())), terminated, bool(truncated), self._info(ego, weighted, ssm, flags)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        self._drop_superseded()
        if self._sim is None:
            raise RuntimeError(f"MergeZoneEnv.render: no simulation ({self._no_simulation_reason()}); call reset()")
        if self._renderer is None:
            from sim_bridge.envs.render import TopDownRenderer
            self._renderer = TopDownRenderer(self._sim.lane_map, self.config["render_size"],
                                             self.config["render_view_m"])
        cw = self._sim.lane_map.lanes[self._lane].carriageway
        return self._renderer.draw(self._frame, self._ego_id, self._forecast_xy(), cw)

    def close(self) -> None:
        self._stop_sumo()
        self._closed = True
        _TORCH_THREADS.release(self)              # ``torch_threads`` holds while the env is open, not after
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._cleanup is not None:
            self._cleanup()

    def __getstate__(self) -> dict[str, Any]:
        """Only an env not yet reset pickles or copies (config, predictors, spaces): from its first reset on it
        holds this process's libsumo simulation, which does not pickle, and a shallow copy shared it (closing the
        copy left the original's step with SUMO's "A network was not yet constructed")."""
        if self._cleanup is not None:
            raise TypeError("MergeZoneEnv: cannot be pickled or copied once reset (it holds this process's libsumo "
                            "simulation); make another (gymnasium.make(env.spec), or the same config) and reset it "
                            "with the same seed for the same episode")
        return self.__dict__.copy()

    # ---------------------------------------------------------------------------------------------- SUMO
    def _start_sumo(self, sumo_seed: int) -> None:
        """Close this env's previous simulation and start a fresh one.

        libsumo runs one simulation per process: when another MergeZoneEnv of this process holds it, that env
        is closed first (its next ``step`` raises until it is reset), as ``check_env`` and notebooks that
        make a second env expect.
        """
        global _OWNER
        import libsumo
        from sim_bridge.simulation import Simulation
        self._stop_sumo()
        backend = self.config["sumo_backend"]           # TraCI's start replaces a connection left open itself
        owner = _OWNER() if _OWNER is not None else None
        if owner is not None and owner is not self:
            owner._stop_sumo()
            owner._preempted = True
        elif _OWNER is not None and owner is None and backend == "libsumo" and libsumo.simulation.isLoaded():
            libsumo.close()          # its env was dropped without close(): nobody can step that simulation
            _OWNER = None
        if self._cleanup is None or not self._cleanup.alive:   # the first reset, or a reset after close()
            self._make_folder()
        if backend == "libsumo" and libsumo.simulation.isLoaded():
            raise RuntimeError("libsumo already runs a simulation in this process (not a MergeZoneEnv's); "
                               "a MergeZoneEnv needs the process's libsumo to itself")
        self._sim = Simulation(self.scenario, self._tmp, ssm=False, backend=backend)
        self._sim.start(sumo_seed)
        _OWNER = weakref.ref(self)
        self._preempted = False
        self._superseded = False
        self._closed = False
        self._sumo = self._sim.sumo
        self.sumo_seed = sumo_seed
        self._ego_id = 0
        self._buffer = None
        self._tick = None
        self._frame = None
        self._ssm_prev = None
        if self.predictors:
            from sim_bridge.online import HistoryBuffer, OnlinePredictor
            _TORCH_THREADS.hold(self, self.config["torch_threads"])
            self._buffer = HistoryBuffer()
            self._online = OnlinePredictor(self.predictors)

    def _make_folder(self) -> None:
        """A folder for SUMO's files (routes, collision output, log), removed on close(), when the env is
        collected, at exit and, in a worker process, when SIGTERM ends it (``remove_at_sigterm``). Made at reset, not in ``__init__``: the env an ``AsyncVectorEnv`` makes in the main
        process only to read the spaces never resets. Under ``temp_dir`` where set (``make_vector_env`` sets a
        folder of the main process, which removes it: gymnasium kills its workers before this clean-up runs)."""
        self._tmp = Path(tempfile.mkdtemp(prefix="lagat_env_", dir=self.config["temp_dir"]))
        self._cleanup = weakref.finalize(self, shutil.rmtree, self._tmp, True)
        remove_at_sigterm(self._cleanup)

    def _drop_superseded(self) -> None:
        """Let go of a simulation that another one of this process replaced (a ``sim_bridge.run`` or any
        ``Simulation`` started after this env's reset: libsumo runs one per process and a start replaces it). Its
        next step would have hit SUMO's "A network was not yet constructed", which did not say why."""
        global _OWNER
        if self._sim is not None and self._sim.superseded:
            self._sim.forget()
            self._sim = None
            self._superseded = True
            if _OWNER is not None and _OWNER() is self:
                _OWNER = None

    def _no_simulation_reason(self) -> str:
        """Why this env has no simulation to step or draw, for the error message.

        Told apart because "reset() was not called" misled after ``close()``, and because a second env in the
        process (a ``SyncVectorEnv`` of two, whose every ``reset`` takes libsumo from the other) needs the way
        out, not a ``reset()`` that would take libsumo back from that env."""
        if self._closed:
            return "close() was called"
        if self._superseded:
            return ("another simulation of this process (a sim_bridge.run, say) started after this env's reset and "
                    "took libsumo over: libsumo runs one per process")
        if self._preempted:
            return ("another MergeZoneEnv of this process started a simulation; libsumo runs one per process, so "
                    "run several envs in processes of their own: gymnasium.make_vec(id, num_envs=N) (async by "
                    "default for this env) or gymnasium.vector.AsyncVectorEnv, not SyncVectorEnv")
        return "reset() was not called"

    def _stop_sumo(self) -> None:
        global _OWNER
        self._drop_superseded()          # not libsumo.close(): the simulation loaded now is another's
        if self._sim is not None:
            self._sim.close()
            self._sim = None
            if _OWNER is not None and _OWNER() is self:
                _OWNER = None

    def _choose_ego_lane(self) -> None:
        """Merge lanes at the start of a scenario route (found once), then this episode's lane."""
        if self._ego_lanes is None:
            self._ego_lanes, self._routes = ego_lane_candidates(self._sim.lane_map, self._sumo)
            if not self._ego_lanes:
                raise EnvConfigError(f"scenario {self.scenario.name!r} (key 'scenario') has no merge, acceleration "
                                     "or on-ramp lane at the start of one of its routes")
        want = self.config["ego_lane"]
        if want is None:
            self._lane = self._ego_lanes[int(self.np_random.integers(len(self._ego_lanes)))]
        elif want in self._ego_lanes:
            self._lane = want
        else:
            raise EnvConfigError(f"ego_lane {want!r} is not a merge lane at the start of a route of "
                                 f"{self.scenario.name!r}; valid: {self._ego_lanes}")

    def _warm_up(self) -> None:
        """Warm-up steps; the last 30 build frames so the neighbours have a history when the ego appears."""
        n = self._sim.n_warmup_steps
        n_frames = 30 if self._buffer is not None else 1
        for _ in range(max(0, n - n_frames)):
            self._sim.advance()
        for _ in range(min(n, n_frames)):
            self._push(self._sim.step())

    def _insert_ego(self) -> None:
        v = self._sumo.vehicle
        cfg = self.config
        vtype = cfg["ego_vtype"] or default_ego_vtype(self.scenario)
        lane_index = self._lane.rsplit("_", 1)[1]
        try:
            v.add(EGO_ID, self._routes[self._lane], typeID=vtype, depart="now", departLane=lane_index,
                  departPos="base", departSpeed=str(cfg["ego_depart_speed"]))
        except self._sumo.TraCIException as exc:
            raise EnvConfigError(f"ego could not be added (keys 'ego_vtype'={vtype!r}, "
                                 f"'ego_depart_speed'={cfg['ego_depart_speed']!r}): {exc}") from exc
        for _ in range(max(1, int(round(cfg["insert_timeout_s"] / self.scenario.step_s)))):
            self._push(self._sim.step())
            if EGO_ID in self._sim.stream.ids:
                break
        else:
            raise RuntimeError(f"SUMO could not insert the ego on {self._lane} within insert_timeout_s="
                               f"{cfg['insert_timeout_s']} s (lane blocked)")
        self._ego_id = self._sim.stream.ids[EGO_ID]
        self._acts_every_step = False     # the ego's vType action step until its first lane-change request
        v.setSpeedMode(EGO_ID, 0)
        if cfg["lane_change_action"]:
            v.setLaneChangeMode(EGO_ID, 0b0100000000)   # no own changes; requests avoid immediate collisions
        if self._ego_row(self._frame) is None:
            raise RuntimeError(f"ego inserted on {self._lane}, outside the study area (lane not recorded)")

    def _push(self, frame: dict[str, np.ndarray]) -> None:
        self._frame = frame
        if self._buffer is not None:
            from sim_bridge.simulation import starting_teleports
            self._buffer.push(frame, restart=starting_teleports(self._sim.stream.ids))

    def _accel(self, a: float) -> float:
        return a * (self.config["max_accel"] if a >= 0 else self.config["max_decel"])

    def _request_lane_change(self, a: float) -> None:
        """Ask SUMO to move the ego one lane left (``a`` > 0.5) or right (< -0.5).

        Before the episode's first request the ego is made to act every SUMO step (``actionStepLength`` = the
        step length, not its vType's 0.5 s of the shipped scenarios): SUMO 1.28 breaks a continuous lane
        change (``--lanechange.duration``) that TraCI requests of a vehicle with strategic changes off (lane-
        change mode 0b0100000000) and an action step longer than the simulation step. From the change on it
        moved the ego twice per step (twice its speed along the road), then crashed when the ego crossed a
        junction: ``FatalTraCIError: Request lateral offset of vehicle 'lagat_ego' for invalid lane``, or a
        segfault in ``simulationStep`` / ``libsumo.close()`` (15 of 60 random-policy episodes on sqm_w2, 10 of
        50 on sqm_w1; none after). The action step is the driver's decision interval, which the agent has
        taken over (its speed is set every step, speed mode 0; no own lane changes), so the ego drives the
        same. It is set at the first request, not at insertion, because the ego's SUMO random draws follow
        its action steps and those draws are shared with the traffic: an episode without a request stays the
        very same episode."""
        offset = 1 if a > 0.5 else -1 if a < -0.5 else 0     # SUMO lane index +1 = one lane to the left
        if offset:
            if not self._acts_every_step:
                self._sumo.vehicle.setActionStepLength(EGO_ID, self.scenario.step_s)
                self._acts_every_step = True
            try:
                self._sumo.vehicle.changeLaneRelative(EGO_ID, offset, self.dt)
            except self._sumo.TraCIException:
                pass   # no lane on that side: the request is ignored, as SUMO ignores an unsafe one

    def _advance(self, accel: float) -> tuple[list[dict], bool, bool]:
        """``frames_per_action`` SUMO steps with the ego's speed set to v + a·dt each step; ends early when
        SUMO teleports the ego (it was stuck for ``time_to_teleport_s``)."""
        frames, collision, teleported = [], False, False
        for _ in range(self.config["frames_per_action"]):
            ego = self._ego_row(self._frame)
            if ego is None:
                break
            v_cmd = max(0.0, float(self._frame["v"][ego]) + accel * self.scenario.step_s)
            self._sumo.vehicle.setSpeed(EGO_ID, v_cmd)
            self._push(self._sim.step())
            frames.append(self._frame)
            collision |= EGO_ID in self._sumo.simulation.getCollidingVehiclesIDList()
            teleported = EGO_ID in self._sumo.simulation.getStartingTeleportIDList()
            if teleported:
                break
        return frames, collision, teleported

    def _ego_row(self, frame: dict[str, np.ndarray] | None) -> int | None:
        if frame is None:
            return None
        hit = np.flatnonzero(frame["vehicle_id"] == self._ego_id)
        return int(hit[0]) if len(hit) else None

    def _dist_to_lane_end(self) -> float:
        """Metres along SUMO's lanes from the ego's front to the end of the lanes it can follow without a lane
        change on its route (SUMO's best lanes): the rest of its lane (through the junction, from an internal
        lane), then each further lane of the chain with the junction lanes before it. Lane lengths, not
        canonical x: x is the arc length of the road's left edge (longer or shorter than a lane on a bend) or a
        projection onto the road's axis (shorter than a ramp at an angle), so x differences are no distances."""
        v, lanes = self._sumo.vehicle, self._sumo.lane
        lane = v.getLaneID(EGO_ID)
        edge_lane, inner = self._leave_junction(lane)
        if not edge_lane:
            return 0.0
        rest = inner + lanes.getLength(edge_lane) - v.getLanePosition(EGO_ID)
        chain = next((e[5] for e in v.getBestLanes(EGO_ID) if e[0] == edge_lane), ()) or (edge_lane,)
        return max(0.0, rest + sum(self._hop_length(a, b) for a, b in zip(chain, chain[1:])))

    def _hop_length(self, lane: str, nxt: str) -> float:
        """Metres from the end of ``lane`` to the end of ``nxt``, the next lane of a chain: the junction's
        internal lanes between them, then ``nxt`` (cached per pair: the net does not change)."""
        length = self._hops.get((lane, nxt))
        if length is None:
            via = next((link[4] for link in self._sumo.lane.getLinks(lane) if link[0] == nxt), "")
            length = self._leave_junction(via)[1] + self._sumo.lane.getLength(nxt)
            self._hops[(lane, nxt)] = length
        return length

    def _leave_junction(self, lane: str) -> tuple[str, float]:
        """The normal lane that ``lane`` is or that its internal (junction) lanes lead to ('' where they lead
        nowhere), and the length of those internal lanes (0 for a normal lane)."""
        length = 0.0
        while lane.startswith(":"):
            length += self._sumo.lane.getLength(lane)
            links = self._sumo.lane.getLinks(lane)
            lane = links[0][0] if links else ""
        return lane, length

    def _merged(self, ego: int) -> bool:
        """On a main lane with the lane change finished (SUMO switches the lane id half-way through it)."""
        lateral = abs(self._sumo.vehicle.getLateralLanePosition(EGO_ID))
        return (not bool(self._frame["is_merge_lane"][ego])) and lateral <= self.config["merge_lateral_tol_m"]

    def _lane_end_distance(self, ego: int) -> float | None:
        """``_dist_to_lane_end`` for an ego on a merge lane (None on a main lane, which does not end), computed
        once per step for both the observation and the ``lane_end`` flag (each is several libsumo calls)."""
        return self._dist_to_lane_end() if bool(self._frame["is_merge_lane"][ego]) else None

    # ---------------------------------------------------------------------------------------- prediction
    def _predict(self) -> None:
        """One tick of the online predictor on the current scene (None when the predictor is 'none')."""
        self._tick = None
        if self._buffer is not None:
            self._tick = self._online.predict(self._buffer.windows(), int(self._frame["frame"][0]))

    def _forecast_xy(self) -> dict[int, np.ndarray]:
        """Vehicle id → forecast centre positions ``[3, 2]`` at 1/3/5 s (absolute canonical x, y)."""
        tick = self._tick
        name = self.predictors[0].name if self.predictors else None
        if tick is None or name not in tick.raw:
            return {}
        last = tick.batch.last_pos.numpy().astype(np.float64)
        ends = np.stack([tick.raw[name][h][:, -1, 0:2].numpy() for h in HORIZON_STEPS], axis=1)
        pos = last[:, None, :] + ends
        return dict(zip(tick.batch.vehicle_id.numpy().tolist(), pos))

    # --------------------------------------------------------------------------------------- observation
    def _neighbours(self, ego: int) -> np.ndarray:
        """Rows of the K nearest vehicles on the ego's carriageway within ``neighbour_radius_m``."""
        f = self._frame
        d = np.hypot(f["x"] - f["x"][ego], f["y"] - f["y"][ego])
        ok = (f["recording"] == f["recording"][ego]) & (d <= self.config["neighbour_radius_m"])
        ok[ego] = False
        rows = np.flatnonzero(ok)
        return rows[np.argsort(d[rows], kind="stable")][: self.config["neighbours"]]

    def _observation(self, ego: int, lane_end: float | None) -> np.ndarray:
        f = self._frame
        cap = self.config["lane_end_cap_m"]
        on_merge = bool(f["is_merge_lane"][ego])
        dist = cap if lane_end is None else min(lane_end, cap)
        ego_vec = [f["v"][ego], f["a"][ego], f["x"][ego], f["y"][ego], f["lane"][ego], f["lane_count"][ego],
                   float(on_merge), dist]
        table = np.zeros((self.config["neighbours"], len(NEIGHBOUR_FEATURES)))
        forecasts = self._forecast_xy()
        ex, ey = float(f["x"][ego]), float(f["y"][ego])
        for k, r in enumerate(self._neighbours(ego)):
            row = [1.0, f["x"][r] - ex, f["y"][r] - ey, f["v"][r] - f["v"][ego], f["lane"][r] - f["lane"][ego],
                   float(f["is_merge_lane"][r]), f["length"][r]]
            fc = forecasts.get(int(f["vehicle_id"][r]))
            if fc is None:
                row += [0.0] * (1 + len(FORECAST_FEATURES))
            else:
                row += [1.0, *(fc - [ex, ey]).ravel()]
            table[k] = row
        obs = np.concatenate([np.asarray(ego_vec, dtype=np.float64), table.ravel()]).astype(np.float32)
        self._last_obs = obs
        return obs

    def _ssm(self, frames: list[dict]) -> dict[str, Any]:
        """TTC / DRAC of this step's simulated frames for the ego, as follower and as leader."""
        f = self._frame
        ego = self._ego_row(f)
        near = np.hypot(f["x"] - f["x"][ego], f["y"] - f["y"][ego]) <= self.config["ssm_radius_m"]
        near &= f["recording"] == f["recording"][ego]
        ids = f["vehicle_id"][near]
        traj, present = track_positions(frames, ids)
        # a vehicle that appeared during the step has no position before it to start from (its made-up start
        # would read as hundreds of m/s): it enters the SSM from the next step on
        near[near] = present[:, 0]
        ids, traj, present = ids[present[:, 0]], traj[present[:, 0]], present[present[:, 0]]
        start = traj[:, 0] - np.stack([f["v"][near] * self.scenario.step_s, np.zeros(len(ids))], axis=1)
        prev = self._prev_positions(ids)
        start = np.where(np.isnan(prev), start, prev)
        e = int(np.flatnonzero(ids == self._ego_id)[0])
        ttc_thr, drac_thr, dt = self.config["ttc_threshold_s"], self.config["drac_threshold_mps2"], self.scenario.step_s
        # frame by frame, each from the one before, so a step of k frames scores as its k one-frame steps would
        min_ttc, max_drac, ttc_frames, drac_frames = np.inf, 0.0, 0, 0
        for j in range(traj.shape[1]):
            if j:
                start = np.where(present[:, j - 1:j], traj[:, j - 1], start)
            ev = ssm_events(traj[:, j:j + 1], f["length"][near], f["width"][near], present[:, j:j + 1], dt=dt,
                            ttc_thr=ttc_thr, drac_thr=drac_thr, start=start)
            ttc = float(min(ev.min_ttc[e].min(initial=np.inf), ev.min_ttc[:, e].min(initial=np.inf)))
            drac = float(max(ev.max_drac[e].max(initial=0.0), ev.max_drac[:, e].max(initial=0.0)))
            ttc_frames, drac_frames = ttc_frames + (ttc < ttc_thr), drac_frames + (drac > drac_thr)
            min_ttc, max_drac = min(min_ttc, ttc), max(max_drac, drac)
        return {"min_ttc_s": min_ttc, "max_drac_mps2": max_drac,
                "ttc_violation": ttc_frames > 0, "drac_exceedance": drac_frames > 0,
                "ttc_violation_s": ttc_frames * dt, "drac_exceedance_s": drac_frames * dt}

    def _prev_positions(self, ids: np.ndarray) -> np.ndarray:
        """Positions of ``ids`` in the frame before this step (NaN where absent)."""
        prev = self._ssm_prev
        out = np.full((len(ids), 2), np.nan)
        if prev is not None:
            rows = {int(v): r for r, v in enumerate(prev["vehicle_id"])}
            for k, vid in enumerate(ids.tolist()):
                r = rows.get(vid)
                if r is not None:
                    out[k] = prev["x"][r], prev["y"][r]
        return out

    def _info(self, ego: int | None, terms: dict[str, float], ssm: dict, flags: dict) -> dict[str, Any]:
        f = self._frame
        ego_ok = ego is not None
        return {
            "t": self._sim.time, "episode_time_s": self._sim.time - self._t0, "sumo_seed": self.sumo_seed,
            "ego_lane_start": self._lane, "ego_x": float(f["x"][ego]) if ego_ok else None,
            "ego_v": float(f["v"][ego]) if ego_ok else None, "ego_lane": int(f["lane"][ego]) if ego_ok else None,
            "reward_terms": terms, "min_ttc_s": ssm.get("min_ttc_s", float("inf")),
            "max_drac_mps2": ssm.get("max_drac_mps2", 0.0), "ttc_violation": bool(ssm.get("ttc_violation", False)),
            "drac_exceedance": bool(ssm.get("drac_exceedance", False)),
            "collision": bool(flags.get("collision", False)), "merged": bool(flags.get("merged", False)),
            "lane_end": bool(flags.get("lane_end", False)), "left": bool(flags.get("left", False)),
            "teleported": bool(flags.get("teleported", False)),
            "predictor": self.config["predictor"],
            "prediction_failed": (self._tick.failed or None) if self._tick is not None else None,
        }


# ---------------------------------------------------------------------------------------------- helpers
def remove_at_sigterm(cleanup: weakref.finalize) -> None:
    """Run ``cleanup`` (an env folder's removal) also when this process is ended by SIGTERM, as gymnasium's own
    ``AsyncVectorEnv`` (``make_vec(..., vectorization_mode="async")``) ends its workers — ``close(terminate=True)``,
    a vector env collected or left open at exit — before their envs' clean-up can run (each left its folder in the
    temp dir). Only in a child process whose SIGTERM nobody handles, from its main thread: a main process, or a
    handler of one's own, is left as it is. A SIGKILL'd worker still leaves its folder (nothing runs then)."""
    global _SIGTERM_PID
    if _SIGTERM_PID != os.getpid():
        if (multiprocessing.parent_process() is None or threading.current_thread() is not threading.main_thread()
                or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
            return
        signal.signal(signal.SIGTERM, _remove_and_terminate)
        _SIGTERM_PID = os.getpid()
    _SIGTERM_CLEANUPS[:] = [c for c in _SIGTERM_CLEANUPS if c.alive] + [cleanup]


def _remove_and_terminate(signum: int, frame: object) -> None:
    """SIGTERM: remove this process's env folders, then end as SIGTERM ends a process (its exit status says so)."""
    if os.getpid() == _SIGTERM_PID:          # not a child forked from this process, which inherited the handler
        for cleanup in _SIGTERM_CLEANUPS:
            cleanup()
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGTERM)


def make_vector_env(num_envs: int = 1, **kwargs: Any) -> "MergeZoneVectorEnv":
    """``num_envs`` MergeZone envs, each in a process of its own (``MergeZoneVectorEnv``, an ``AsyncVectorEnv``);
    ``kwargs`` go to ``gymnasium.make`` (config keys, ``render_mode``, ``max_episode_steps``). Workers are spawned
    (a script needs the ``__main__`` guard): forked after the main process loaded a model, they hung.

    The env's ``vector_entry_point``, so that ``gymnasium.make_vec(id, num_envs=N)`` works: without one
    make_vec defaults to ``SyncVectorEnv``, all envs in one process, where libsumo runs one simulation, so each
    sub-env's reset took it from the one before and the first ``step`` raised. Pass
    ``vectorization_mode="async"`` to make_vec for its ``wrappers`` / ``vector_kwargs`` (this mode refuses
    them; its workers remove their folders on ``close()`` and when terminated, ``remove_at_sigterm``)."""
    if not isinstance(num_envs, numbers.Integral) or num_envs < 1:
        raise EnvConfigError(f"num_envs: expected an integer >= 1, got {num_envs!r}")
    return MergeZoneVectorEnv(int(num_envs), kwargs)


class MergeZoneVectorEnv(gym.vector.AsyncVectorEnv):
    """An ``AsyncVectorEnv`` of MergeZone envs whose SUMO folders lie in one folder of this (the main) process,
    removed on ``close()``, when the vector env is collected and at exit.

    gymnasium kills the workers (``close(terminate=True)``, collection without ``close()``, daemon processes at
    exit) before their envs' own clean-up runs: each sub-env left its folder (~12 KB) in the temp dir."""

    def __init__(self, num_envs: int, kwargs: dict[str, Any]) -> None:
        from functools import partial
        if kwargs.get("temp_dir") is not None:
            merge_config(MergeZoneEnv.default_config(), {"temp_dir": kwargs["temp_dir"]})   # gym.make's error
        folder = tempfile.mkdtemp(prefix="lagat_vec_", dir=kwargs.get("temp_dir"))
        self._remove_folder = weakref.finalize(self, shutil.rmtree, folder, True)
        # the module-qualified id registers the env in a worker that did not inherit the registry (spawn)
        make = partial(gym.make, "sim_bridge.envs:lagat/MergeZone-v0", **{**kwargs, "temp_dir": folder})
        try:
            # spawned, not forked: gymnasium makes one env here first (for the spaces), whose model loading runs
            # torch's OpenMP pool, and a worker forked after that hung in its own model's load_state_dict
            super().__init__([make] * num_envs, context="spawn")
        except BaseException:
            self._remove_folder()
            raise

    def close_extras(self, timeout: float | None = None, terminate: bool = False) -> None:
        try:
            super().close_extras(timeout=timeout, terminate=terminate)
        finally:
            self._remove_folder()


def merge_config(base: dict[str, Any], user: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated with ``user``; an unknown key or a bad value raises ``EnvConfigError`` naming it."""
    unknown = sorted(set(user) - set(base))
    if unknown:
        raise EnvConfigError(f"unknown MergeZone config key(s) {unknown}; valid keys: {', '.join(sorted(base))}")
    cfg = {**base, **user}
    positive = ("duration_s", "neighbour_radius_m", "ssm_radius_m", "ttc_threshold_s", "drac_threshold_mps2",
                "max_accel", "max_decel", "insert_timeout_s", "lane_end_cap_m", "render_view_m")
    for key in positive:
        if cfg[key] is None and key in ("ttc_threshold_s", "drac_threshold_mps2"):
            continue                                    # the scenario's threshold (MergeZoneEnv.__init__)
        _number(cfg, key, lambda x: x > 0, "> 0")
    for key in ("warmup_s", "lane_end_margin_m", "merge_lateral_tol_m"):
        _number(cfg, key, lambda x: x >= 0, ">= 0")
    for key in REWARD_KEYS.values():
        _number(cfg, key, lambda x: True, "finite")
    for key in ("frames_per_action", "neighbours", "torch_threads"):
        if not isinstance(cfg[key], numbers.Integral) or isinstance(cfg[key], (bool, np.bool_)) or cfg[key] < 1:
            raise EnvConfigError(f"config key {key!r}: expected an integer >= 1, got {cfg[key]!r}")
        cfg[key] = int(cfg[key])                        # numpy integers (from tuners) included
    if not isinstance(cfg["scenario"], (str, Path)):
        raise EnvConfigError(f"config key 'scenario': expected a scenario name or .toml path, got {cfg['scenario']!r}")
    for key in ("checkpoint", "temp_dir", "ego_lane", "ego_vtype"):
        path = key in ("checkpoint", "temp_dir")
        if cfg[key] is not None and not isinstance(cfg[key], (str, Path) if path else str):
            raise EnvConfigError(f"config key {key!r}: expected None or a {'path' if path else 'string'}"
                                 f", got {cfg[key]!r}")
    if cfg["temp_dir"] is not None and not Path(cfg["temp_dir"]).is_dir():
        raise EnvConfigError(f"config key 'temp_dir': {cfg['temp_dir']} is not a folder")
    try:
        check_backend(cfg["sumo_backend"])
    except BackendError as exc:
        raise EnvConfigError(f"config key 'sumo_backend': {exc}") from None
    for key in ("lane_change_action", "sumo_warnings"):
        if not isinstance(cfg[key], bool):
            raise EnvConfigError(f"config key {key!r}: expected True or False, got {cfg[key]!r}")
    pred = cfg["predictor"]
    labelled = isinstance(pred, str) and "=" in pred     # checked on load by sim_bridge.online.resolve_predictors
    if not labelled and (not isinstance(pred, str) or pred.lower() not in PREDICTOR_NAMES):
        raise EnvConfigError(f"config key 'predictor': {pred!r} is not one of {', '.join(PREDICTOR_NAMES)}, "
                             "LABEL=CHECKPOINT or LABEL=module.path:attribute (a predictor of one's own)")
    cfg["predictor"] = pred if labelled else pred.lower()      # a path or module path keeps its case
    size = cfg["render_size"]
    if not (isinstance(size, (tuple, list)) and len(size) == 2 and all(isinstance(s, int) and s >= 16 for s in size)):
        raise EnvConfigError(f"config key 'render_size': expected (width, height) in pixels >= 16, got {size!r}")
    cfg["render_size"] = tuple(size)
    speed = cfg["ego_depart_speed"]
    if not (speed in ("max", "desired", "speedLimit", "random") or
            (isinstance(speed, (int, float)) and not isinstance(speed, bool) and speed >= 0)):
        raise EnvConfigError(f"config key 'ego_depart_speed': {speed!r} (a speed >= 0 in m/s, or max, desired, "
                             "speedLimit, random)")
    return cfg


def _number(cfg: dict, key: str, ok, what: str) -> None:
    val = cfg[key]
    if isinstance(val, (bool, np.bool_)) or not isinstance(val, numbers.Real) or not np.isfinite(val) or not ok(val):
        raise EnvConfigError(f"config key {key!r}: expected a number {what}, got {val!r}")
    cfg[key] = float(val)                               # numpy scalars included


def episode_scenario(cfg: dict[str, Any]) -> ScenarioConfig:
    """The scenario with the env's warm-up and a duration that outlasts insertion + episode."""
    try:
        sc = load_scenario(cfg["scenario"])
    except ValueError as exc:
        raise EnvConfigError(f"config key 'scenario': {exc}") from exc
    extra = tuple(sc.sumo.extra_args) + (() if cfg["sumo_warnings"] else ("--no-warnings", "true"))
    return dataclasses.replace(sc, warmup_s=float(cfg["warmup_s"]),
                               duration_s=float(cfg["insert_timeout_s"] + cfg["duration_s"] + 10.0),
                               sumo=dataclasses.replace(sc.sumo, extra_args=extra))


def load_env_predictors(name: str, checkpoint: str | Path | None) -> list:
    """``[]`` for ``"none"``, else the one predictor via the closed loop's resolve/load functions (a predictor of
    one's own is imported and checked here, before SUMO starts)."""
    if name == "none":
        return []
    from lagat.predictors import REFERENCE_CHECKPOINT, PredictorError
    from sim_bridge.online import load_predictors, resolve_predictors
    path = Path(checkpoint) if checkpoint is not None else REFERENCE_CHECKPOINT
    if checkpoint is not None and not path.is_file():
        raise EnvConfigError(f"config key 'checkpoint': {path} not found")
    try:
        spec = resolve_predictors([name], path)
    except FileNotFoundError as exc:
        hint = "" if "=" in name else "; pass checkpoint=PATH, or predictor='cv' / 'none'"
        raise EnvConfigError(f"config key 'predictor'={name!r}: {exc}{hint}") from exc
    except ValueError as exc:                  # a label resolve_predictors refuses (PredictorError included)
        raise EnvConfigError(f"config key 'predictor': {exc}") from exc
    try:
        return load_predictors(spec)
    except PredictorError as exc:
        raise EnvConfigError(f"config key 'predictor': {exc}") from exc


def ego_lane_candidates(lane_map, sumo) -> tuple[list[str], dict[str, str]]:
    """Merge / acceleration / on-ramp lanes (recorded) on the first edge of a loaded route, and a route id
    for each (the first route, in SUMO's id order, starting on that edge)."""
    routes: dict[str, str] = {}
    for rid in sorted(sumo.route.getIDList()):
        edges = sumo.route.getEdges(rid)
        if not edges:
            continue
        for lane_id, info in lane_map.lanes.items():
            if (lane_id.rsplit("_", 1)[0] == edges[0] and not lane_id.startswith(":") and info.record
                    and info.role in EGO_ROLES):
                routes.setdefault(lane_id, rid)
    return sorted(routes), routes


def routes_file_vtypes(path: str | Path) -> list[tuple[str, str]]:
    """``(id, vClass)`` of every ``<vType>`` of a routes file, in file order (also inside a
    ``<vTypeDistribution>``; SUMO's default vClass is ``passenger``); [] when it cannot be read as XML (SUMO
    itself then reports the file)."""
    import xml.etree.ElementTree as ET
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError):
        return []
    return [(el.get("id", ""), el.get("vClass", "passenger")) for el in root.iter("vType") if el.get("id")]


def default_ego_vtype(sc: ScenarioConfig) -> str:
    """The scenario's first passenger vType (else its first vType, else SUMO's default). A scenario with a
    ``routes_file`` has its vTypes there, not in ``[[vtypes]]``: without reading it, the ego of a user's net was
    SUMO's ``DEFAULT_VEHTYPE`` (5 m long, its own driver parameters) instead of the user's car."""
    types = ([(vt.id, vt.vclass) for vt in sc.vtypes] if sc.routes_file is None
             else routes_file_vtypes(sc.routes_file))
    for vid, vclass in types:
        if vclass == "passenger":
            return vid
    return types[0][0] if types else "DEFAULT_VEHTYPE"


def track_positions(frames: list[dict], ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[N, T, 2]`` canonical positions of ``ids`` over ``frames`` and ``[N, T]`` presence."""
    traj = np.zeros((len(ids), len(frames), 2))
    present = np.zeros((len(ids), len(frames)), dtype=bool)
    for t, fr in enumerate(frames):
        order = np.argsort(fr["vehicle_id"])
        sorted_ids = fr["vehicle_id"][order]
        pos = np.clip(np.searchsorted(sorted_ids, ids), 0, max(len(sorted_ids) - 1, 0))
        hit = (sorted_ids[pos] == ids) if len(sorted_ids) else np.zeros(len(ids), bool)
        rows = order[pos[hit]]
        traj[hit, t, 0], traj[hit, t, 1] = fr["x"][rows], fr["y"][rows]
        present[hit, t] = True
    return traj, present
