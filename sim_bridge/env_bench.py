"""``python -m sim_bridge.env_bench``: agent steps per second of ``lagat/MergeZone-v0`` per predictor.

For each predictor (default ``lagat,cv,none``; any value of the env's ``predictor`` key, so also
``LABEL=CHECKPOINT`` and ``LABEL=module.path:attribute`` as in ``sim_bridge.run``) the env runs seeded
random-policy episodes until ``--steps`` agent steps are done; variants alternate ``--repeats`` times (median kept), all in this process
and on the same seeds, so every variant drives the same SUMO episodes (the reward and the simulation do not
depend on the predictor; only the observation's forecasts do). Before them, one short untimed pass of each
variant (the process's first imports and libsumo start, each model's first forward pass: ~0.6 s that the
first variant's reset would otherwise carry). Reported: agent steps/s over ``step()`` calls
only (wall and CPU time of this process: libsumo and torch run in-process), the same including the resets
(SUMO restart + warm-up + ego insertion), the median reset time, and the share of observed neighbours that
carry a forecast; then the returns and outcomes of the complete episodes (identical across predictors
when the simulation is deterministic: same seeds, same seeded actions). Without the reference checkpoint (and no ``--checkpoint``) an untrained LA-GAT of the same
architecture is used: the same compute, said in the output. Figures only, no assertions.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from lagat.cli_checks import interrupted, refuse_below_one
from lagat.omp import passive_omp_wait

WARMUP_STEPS = 5   # agent steps of the untimed pass of each variant before the measured ones


def bench_variant(predictor: str, checkpoint: Path | None, steps: int, seed: int, env_options: dict) -> dict:
    """One measurement: ``steps`` agent steps of seeded random-policy episodes."""
    import gymnasium as gym
    import sim_bridge.envs  # noqa: F401  (registers the env)
    from sim_bridge.envs.merge_zone import NEIGHBOUR_FEATURES, EGO_FEATURES

    env = gym.make("lagat/MergeZone-v0", predictor=predictor,
                   checkpoint=str(checkpoint) if checkpoint and predictor != "none" else None, **env_options)
    n_nb = len(NEIGHBOUR_FEATURES)
    fv = NEIGHBOUR_FEATURES.index("forecast_valid")
    step_wall = step_cpu = 0.0
    resets: list[float] = []
    done_steps, episodes, present, with_forecast = 0, 0, 0, 0
    returns: list[float] = []
    outcomes: dict[str, int] = {}
    t_all, c_all = time.perf_counter(), time.process_time()
    try:
        while done_steps < steps:
            t0 = time.perf_counter()
            env.reset(seed=seed + episodes)
            resets.append(time.perf_counter() - t0)
            env.action_space.seed(seed + episodes)
            episodes += 1
            ret = 0.0
            while done_steps < steps:
                action = env.action_space.sample()
                t0, c0 = time.perf_counter(), time.process_time()
                obs, reward, term, trunc, info = env.step(action)
                step_wall += time.perf_counter() - t0
                step_cpu += time.process_time() - c0
                done_steps += 1
                ret += reward
                nb = obs[len(EGO_FEATURES):].reshape(-1, n_nb)
                present += int((nb[:, 0] > 0).sum())
                with_forecast += int((nb[:, fv] > 0).sum())
                if term or trunc:
                    returns.append(ret)
                    why = next((k for k in ("merged", "collision", "lane_end", "left") if info[k]), "truncated")
                    outcomes[why] = outcomes.get(why, 0) + 1
                    break
    finally:
        env.close()
    return {"predictor": predictor, "steps": done_steps, "episodes": episodes,
            "steps_per_s_wall": done_steps / step_wall, "steps_per_s_cpu": done_steps / step_cpu,
            "steps_per_s_with_resets": done_steps / (time.perf_counter() - t_all),
            "cpu_with_resets": done_steps / (time.process_time() - c_all),
            "reset_s": statistics.median(resets), "forecast_share": with_forecast / max(present, 1),
            "returns": returns, "outcomes": outcomes}


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace, names: list[str]) -> None:
    """Refuse (exit 2, naming the flag) what ended in a traceback: ``--steps 0`` divided by zero, ``--repeats 0``
    took the median of nothing, an unknown scenario was the env's exception after the imports, ``--seed -1``
    gymnasium's. ``--warmup`` and ``--seed`` are held to ``sim_bridge.run``'s rules (``with_overrides``)."""
    from sim_bridge.scenario import ScenarioError, load_scenario
    refuse_below_one(parser, args, "steps", "repeats", "frames_per_action", "torch_threads")
    if not names:
        parser.error(f"--predictors {args.predictors!r}: give a comma list of predictors")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        parser.error(f"--checkpoint {args.checkpoint}: checkpoint file not found")
    try:
        load_scenario(args.scenario).with_overrides(warmup_s=args.warmup, seed=args.seed)
    except ScenarioError as exc:
        parser.error(str(exc))


def predictor_labels(parser: argparse.ArgumentParser, args: argparse.Namespace, names: list[str],
                     checkpoint: Path | None) -> dict[str, str]:
    """Each ``--predictors`` value's label (the table's row), resolved as the env and ``sim_bridge.run``
    resolve it (``resolve_predictors``: built-in names, ``LABEL=CHECKPOINT``, ``LABEL=module.path:attribute``),
    so a wrong one is refused (exit 2, naming the flag) before any env starts."""
    from lagat.predictors import REFERENCE_CHECKPOINT
    from sim_bridge.envs.merge_zone import PREDICTOR_NAMES
    from sim_bridge.online import resolve_predictors
    unknown = [n for n in names if "=" not in n and n.lower() not in PREDICTOR_NAMES]
    if unknown:     # the env's names (with none): resolve_predictors' message, of sim_bridge.run's, left none out
        parser.error(f"--predictors {args.predictors!r}: unknown predictor {unknown[0]!r}; choose from "
                     f"{', '.join(PREDICTOR_NAMES)} or give LABEL=CHECKPOINT or LABEL=module.path:attribute")
    models = [n for n in names if n.lower() != "none"]
    try:
        spec = resolve_predictors(models, checkpoint or REFERENCE_CHECKPOINT)
    except (ValueError, FileNotFoundError) as exc:
        parser.error(f"--predictors {args.predictors!r}: {exc}")
    return {**dict(zip(models, (label for label, _ in spec))), **{n: "none" for n in names if n not in models}}


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.env_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="sqm_w2")
    parser.add_argument("--predictors", default="lagat,cv,none",
                        help="comma list of lagat,nolane,lstm,cv,ca,none, LABEL=CHECKPOINT or "
                             "LABEL=module.path:attribute (as in sim_bridge.run)")
    parser.add_argument("--checkpoint", type=Path, help="LA-GAT checkpoint (default: the reference one)")
    parser.add_argument("--steps", type=int, default=600, help="agent steps per measurement")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--warmup", type=float, default=30.0, help="env warmup_s")
    parser.add_argument("--frames-per-action", type=int, default=1)
    parser.add_argument("--torch-threads", type=int, default=1)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    passive_omp_wait(args.torch_threads)     # before torch loads (check_args resolves the predictors)
    from lagat.predictors import REFERENCE_CHECKPOINT
    names = [n.strip() for n in args.predictors.split(",") if n.strip()]
    check_args(parser, args, names)
    from lagat.checkpoint import CheckpointError
    from sim_bridge.envs.merge_zone import EnvConfigError
    ckpt = args.checkpoint
    tmp = None
    if ckpt is None and REFERENCE_CHECKPOINT.is_file():
        ckpt = REFERENCE_CHECKPOINT
    if ckpt is None and "lagat" in names:
        from lagat.checkpoint import save_checkpoint
        from lagat.model import LAGAT, ModelConfig
        tmp = tempfile.TemporaryDirectory(prefix="env_bench_")
        ckpt = save_checkpoint(Path(tmp.name) / "lagat_finetuned.pt", LAGAT(ModelConfig(kind="lagat")), r_max=30.0)
        print(f"no checkpoint at {REFERENCE_CHECKPOINT}: LA-GAT is an UNTRAINED model of the same architecture "
              "(same compute per step)")
    labels = predictor_labels(parser, args, names, ckpt)
    options = {"scenario": args.scenario, "warmup_s": args.warmup, "frames_per_action": args.frames_per_action,
               "torch_threads": args.torch_threads}
    runs: dict[str, list[dict]] = {n: [] for n in names}
    try:
        for name in names:      # untimed: imports, libsumo's first start and each model's first forward pass
            bench_variant(name, ckpt, WARMUP_STEPS, args.seed, options)
        for _ in range(args.repeats):
            for name in names:
                runs[name].append(bench_variant(name, ckpt, args.steps, args.seed, options))
    except (EnvConfigError, CheckpointError) as exc:   # a bad checkpoint or env option, named by the env: before any timing
        parser.exit(2, f"error: {exc}\n")
    except KeyboardInterrupt:   # was a traceback; each env closes its SUMO on the way out
        done = sum(map(len, runs.values()))
        return interrupted(f"{done} of {args.repeats * len(names)} measurements done, no table printed")
    finally:
        if tmp is not None:     # the untrained model's checkpoint
            tmp.cleanup()
    print(f"lagat/MergeZone-v0 on {args.scenario}: {args.steps} agent steps x {args.repeats} repeats "
          f"(median), frames_per_action {args.frames_per_action} ({0.1 * args.frames_per_action:g} s per step), "
          f"warm-up {args.warmup:g} s, torch threads {args.torch_threads}, checkpoint {ckpt if 'lagat' in names else '-'}")
    print(f"{'predictor':>9} | {'steps/s wall':>12} | {'steps/s cpu':>11} | {'incl. resets':>12} | "
          f"{'reset s':>7} | {'episodes':>8} | forecast share")
    med = lambda rs, k: statistics.median(r[k] for r in rs)  # noqa: E731
    for name, rs in runs.items():
        print(f"{labels[name]:>9} | {med(rs, 'steps_per_s_wall'):12.1f} | {med(rs, 'steps_per_s_cpu'):11.1f} | "
              f"{med(rs, 'steps_per_s_with_resets'):12.1f} | {med(rs, 'reset_s'):7.2f} | {rs[0]['episodes']:8d} | "
              f"{np.mean([r['forecast_share'] for r in rs]):.2f}")
    for name, rs in runs.items():
        r = rs[0]
        print(f"{labels[name]:>9}: {len(r['returns'])} complete random-policy episodes (seeds {args.seed}..), returns "
              f"{', '.join(f'{x:.2f}' for x in r['returns'])}; outcomes {r['outcomes']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
